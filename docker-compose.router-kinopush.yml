# Fallback router: the Zenoh router of our own image (a Python session in router mode), for
# machines that cannot pull the official eclipse/zenoh image. Use it on top of the main file:
#   docker compose -f docker-compose.yml -f docker-compose.router-kinopush.yml up -d
services:
  router:
    image: kinopush:latest
    entrypoint: ["kinopush"]
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 2s
      timeout: 2s
      retries: 30
