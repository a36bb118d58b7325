# docker compose -f deploy/compose.yaml up --build   (or: podman-compose)
# gRPC on localhost:50051, HTTP/JSON on localhost:8080.
services:
  gantrack:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: gantrack:latest
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    environment:
      GANTRACK_LOG_FORMAT: json
      GANTRACK_MAX_SCENES: "1000"
      GANTRACK_SCENE_IDLE_TIMEOUT_S: "300"
      # GANTRACK_AUTH_TOKEN: change-me   # enables bearer-token authentication
    # Another model set without rebuilding: mount it over the shipped one.
    # volumes:
    #   - ./my-models:/app/models:ro
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
