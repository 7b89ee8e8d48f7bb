# kinopush co-simulation: one Zenoh router (the official image) and the four services as its
# clients. Keys, rates and publishers: protocol/manifest.toml. Each service runs the same
# command a user would type by hand. Replace a service by pointing your own container (or
# process) at tcp/router:7447 with the same keys.
#
# The run is driven by a supervisor that publishes the task and records every key:
#   docker compose run --rm supervisor          (see README, "Docker")
# Scenario: set KINOPUSH_SCENARIO (default scenarios/stand.toml); the run id is its run.name.
x-service: &service
  build: .
  image: kinopush:latest
  depends_on: [router]
  volumes:
    - ./scenarios:/opt/kinopush/scenarios:ro
    - ./runs:/opt/kinopush/runs

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:7447:7447"  # this machine only (see README, "Security")

  plant:
    <<: *service
    command: ["service", "plant", "--scenario", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  planner:
    <<: *service
    command: ["service", "planner", "--scenario", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  controller:
    <<: *service
    command: ["service", "controller", "--scenario", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  mapper:
    <<: *service
    command: ["service", "mapper", "--scenario", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--zenoh-mode", "client"]

  supervisor:
    <<: *service
    depends_on: [router, plant, planner, controller, mapper]
    command: ["supervise", "${KINOPUSH_SCENARIO:-scenarios/stand.toml}", "--connect", "tcp/router:7447", "--out", "runs"]
    profiles: ["run"]
