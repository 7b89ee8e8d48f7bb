# kinopush co-simulation: one Zenoh router and the four services as its clients. Keys, rates and
# publishers: protocol/manifest.toml. Each service runs the same command a user types by hand and
# needs nothing but the router: it serves run after run, each built from the run description the
# supervisor publishes (protocol/README.md, "The run description"). Replace a service by pointing
# your own container (or process) at tcp/router:7447 with the same keys.
#
#   docker compose up -d                                         # once: router + four services
#   docker compose run --rm supervisor                           # a run (recorded in ./runs)
#   KINOPUSH_SCENARIO=scenarios/push_10kg.toml docker compose run --rm supervisor   # and another
#
# Where the official router image cannot be pulled, run the router from our own image instead:
#   docker compose -f docker-compose.yml -f docker-compose.router-kinopush.yml up -d
# tests/compose/run.sh does all of it on a fresh machine, without any image registry (README, "Docker").
x-service: &service
  image: kinopush:latest
  build:
    context: .
    network: host  # where pip reaches the package index only through the host's network
    args:
      BASE_IMAGE: ${KINOPUSH_BASE_IMAGE:-python:3.11-slim}
  init: true  # a real PID 1 (tini): signals reach kinopush, zombies are reaped
  depends_on:
    router:
      condition: service_healthy
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    # REST plugin on the container's loopback only (it does not authenticate): the healthcheck asks it
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "127.0.0.1:8000"]
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null 'http://127.0.0.1:8000/@/*/router' || exit 1"]
      interval: 2s
      timeout: 2s
      retries: 30
    # It listens on the compose network (the containers reach it as tcp/router:7447). No host
    # port by default; to reach it from the host (kinopush echo / keys, your own service outside
    # Docker), publish it on loopback only (README, "Security"):
    # ports:
    #   - "127.0.0.1:7447:7447"

  plant:
    <<: *service
    command: ["service", "plant", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  planner:
    <<: *service
    command: ["service", "planner", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  controller:
    <<: *service
    command: ["service", "controller", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  mapper:
    <<: *service
    command: ["service", "mapper", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  supervisor:
    <<: *service
    restart: "no"
    depends_on:
      router:
        condition: service_healthy
      plant:
        condition: service_started
      planner:
        condition: service_started
      controller:
        condition: service_started
      mapper:
        condition: service_started
    # the only container that reads a scenario: ./scenarios is mounted, ./runs gets the recording
    volumes:
      - ./scenarios:/opt/kinopush/scenarios:ro
      - ./runs:/opt/kinopush/runs
    command: ["supervise", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--out", "runs"]
    profiles: ["run"]
