# Scale-out on one host (docs/service.md, Scale-out): one zenoh router, two service
# instances that stand by for each other, the simulator harness driving 40 plants by key
# through the router, and Prometheus scraping both instances.
#   docker compose -p wncs-edge -f deploy/compose.yaml up --build
#   docker compose -p wncs-edge -f deploy/compose.yaml logs -f sim
#   docker compose -p wncs-edge -f deploy/compose.yaml down -v
# (docker-compose 1.29, Debian's, reads it too: no top-level name, the project by -p.)
# Host ports (loopback only): instance a's HTTP on 8000, b's on 8001, Prometheus on 9090
# (WNCS_A_PORT, WNCS_B_PORT, WNCS_PROMETHEUS_PORT). A 307 names the owner's address on
# the compose network (http://instance-b:8000/...). The plants' state, and the snapshots
# each keeps as the other's standby, go to a volume per instance; snapshots every 10
# slots. BASE_IMAGE is the images' base (default python:3.11-slim), PROMETHEUS_IMAGE
# Prometheus's (default prom/prometheus).

x-instance: &instance
  image: wncs-edge
  build:
    context: ..
    dockerfile: Dockerfile
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
  depends_on:
    router:
      condition: service_healthy
  restart: unless-stopped
  environment:
    WNCS_ZENOH__LISTEN: "[]"  # a client of the router: it listens on nothing itself

services:
  router:
    image: wncs-edge
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    command: ["python", "-m", "service", "router", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped
    healthcheck:  # the router serves no HTTP: its zenoh port accepts connections
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 5s
      timeout: 3s
      retries: 12

  instance-a:
    <<: *instance
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--instance", "a", "--instances", "a,b", "--standby-for", "b",
              "--url", "http://instance-a:8000", "--state-every", "10"]
    ports: ["127.0.0.1:${WNCS_A_PORT:-8000}:8000"]
    volumes: ["state-a:/var/lib/wncs"]

  instance-b:
    <<: *instance
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--instance", "b", "--instances", "a,b", "--standby-for", "a",
              "--url", "http://instance-b:8000", "--state-every", "10"]
    ports: ["127.0.0.1:${WNCS_B_PORT:-8001}:8000"]
    volumes: ["state-b:/var/lib/wncs"]

  sim:
    image: wncs-edge-sim
    build:
      context: ..
      dockerfile: Dockerfile
      target: sim
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    depends_on:
      instance-a:
        condition: service_healthy
      instance-b:
        condition: service_healthy
    # the plants are created through instance a (the 307s followed to their owners); their
    # slots go over zenoh by key to whichever instance owns each plant
    command: ["python", "-m", "sim", "run", "--transport", "zenoh",
              "--connect", "tcp/router:7447", "--url", "http://instance-a:8000",
              "--plants", "40", "--slots", "100000", "--slot-ms", "10",
              "--json"]
    healthcheck:
      disable: true
    restart: "no"

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus}
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:${WNCS_PROMETHEUS_PORT:-9090}:9090"]
    depends_on: [instance-a, instance-b]

volumes:
  state-a:
  state-b:
