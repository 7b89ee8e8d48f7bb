# Security on for docker compose (README, "Security"): every session authenticates
# (Zenoh user/password) and the router's access control (from protocol/manifest.toml) lets
# each service publish only its own keys. First write the credentials, then start:
#   kinopush secure init secure
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml run --rm supervisor
# Each container mounts only its own key (secure/<name>.key); the router its passwords and
# settings (secure/zenohd.json5, the same access control kinopush.security.acl derives).
# Where the official router image cannot be pulled, put the fallback router file last:
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml -f docker-compose.router-kinopush.yml up -d
# (`kinopush router` then finds the passwords through KINOPUSH_SECURE).
services:
  router:
    # the REST plugin (the healthcheck) on the container's loopback only: it does not authenticate
    command: ["-c", "/secure/zenohd.json5", "--rest-http-port", "127.0.0.1:8000"]
    environment: {KINOPUSH_SECURE: /secure}
    volumes:
      - ./secure/zenohd.json5:/secure/zenohd.json5:ro
      - ./secure/passwords.txt:/secure/passwords.txt:ro

  plant:
    environment: {KINOPUSH_SECURE: /secure}
    volumes: ["./secure/plant.key:/secure/plant.key:ro"]

  planner:
    environment: {KINOPUSH_SECURE: /secure}
    volumes: ["./secure/planner.key:/secure/planner.key:ro"]

  controller:
    environment: {KINOPUSH_SECURE: /secure}
    volumes: ["./secure/controller.key:/secure/controller.key:ro"]

  mapper:
    environment: {KINOPUSH_SECURE: /secure}
    volumes: ["./secure/mapper.key:/secure/mapper.key:ro"]

  supervisor:
    environment: {KINOPUSH_SECURE: /secure}
    volumes: ["./secure/supervisor.key:/secure/supervisor.key:ro"]
