# docker compose -f docker/compose.yaml up --build
services:
  currents:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: currents-service
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - currents-data:/data
    environment:
      CURRENTS_MAX_UPLOAD_MB: "64"
    # PoCL uses as many threads as the CPU allowance (override: CURRENTS_POCL_THREADS)
    cpus: 4
    restart: unless-stopped

volumes:
  currents-data:
