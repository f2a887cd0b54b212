# Three replicas of fapc-server behind nginx hashing x-fapc-session.
#   docker compose -f docker/compose.yaml up --build
#   fapc-loadtest --target localhost:50051 --sessions 8 --synthetic
name: fapc
x-replica: &replica
  build: { context: .., dockerfile: docker/Dockerfile }
  image: fapc-server:cpu
  environment:
    FAPC_LIMITS_MAX_SESSIONS: "16"
    FAPC_GRACE_S: "20"
  stop_grace_period: 30s
  deploy:
    resources:
      limits: { cpus: "2", memory: 4g }
services:
  fapc-1: *replica
  fapc-2: *replica
  fapc-3: *replica
  proxy:
    image: nginx:1.27-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports: ["50051:50051"]
    depends_on:
      fapc-1: { condition: service_healthy }
      fapc-2: { condition: service_healthy }
      fapc-3: { condition: service_healthy }
