services:
  aircode-db:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8000:8000"
    volumes:
      - aircode-data:/data
    environment:
      AIRCODE_LOG_LEVEL: info
    restart: unless-stopped
    stop_grace_period: 30s

volumes:
  aircode-data:
