# Three replicas of fapc-server behind nginx hashing x-fapc-session, sharing a snapshot
# volume so that a stopped replica's sessions resume on the others. Works with Compose v2
# (`docker compose`) and v1 (`docker-compose` 1.29, Debian's), hence `version: "2.4"` and no
# top-level `name:` (give the project name with -p):
#   docker compose -p fapc -f docker/compose.yaml up -d --build
#   fapc-loadtest --target localhost:50051 --sessions 8 --synthetic
# Images and ports come from the environment (defaults: a machine with internet):
#   FAPC_IMAGE         the server image (fapc-server:cpu, built from docker/Dockerfile)
#   FAPC_PYTHON_IMAGE  its PYTHON_IMAGE build argument (python:3.11-slim)
#   FAPC_PROXY_IMAGE   the nginx image (nginx:1.27-alpine; docker/Dockerfile.nginx builds
#                      fapc-proxy:nginx from Debian's nginx for machines without Docker Hub)
#   FAPC_PROXY_PORT    the proxy's port on the host (50051)
# docker/README.md has the offline way (docker/build_offline.sh, then `up` without --build).
version: "2.4"
x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      PYTHON_IMAGE: ${FAPC_PYTHON_IMAGE:-python:3.11-slim}
  image: ${FAPC_IMAGE:-fapc-server:cpu}
  environment:
    FAPC_LIMITS_MAX_SESSIONS: "16"
    FAPC_GRACE_S: "20"
    FAPC_SNAPSHOTS_STORE: dir
    FAPC_SNAPSHOTS_PATH: /snapshots
  volumes:
    - snapshots:/snapshots
  stop_grace_period: 30s
  cpus: 2
  mem_limit: 4g
services:
  fapc-1: *replica
  fapc-2: *replica
  fapc-3: *replica
  proxy:
    image: ${FAPC_PROXY_IMAGE:-nginx:1.27-alpine}
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports: ["${FAPC_PROXY_PORT:-50051}:50051"]
    depends_on:
      fapc-1: { condition: service_healthy }
      fapc-2: { condition: service_healthy }
      fapc-3: { condition: service_healthy }
volumes:
  snapshots: {}
