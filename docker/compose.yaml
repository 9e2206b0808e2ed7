# Start:   docker compose -f docker/compose.yaml up -d
# The server binds 0.0.0.0 inside the container, so it refuses to start open: create a key
# first (printed once; the SDK sends it as a bearer token):
#   docker compose -f docker/compose.yaml run --rm aircode-db \
#     aircode-db keys create --data-dir /data --map '*' --scope write
# (or, on a trusted network only, append --insecure to the command below).
services:
  aircode-db:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["aircode-db", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - aircode-data:/data
    environment:
      AIRCODE_LOG_LEVEL: info
    restart: unless-stopped
    stop_grace_period: 30s

volumes:
  aircode-data:
