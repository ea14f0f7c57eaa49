# docker compose -f docker/compose.yaml up --build
#   the service alone; with `--profile cluster`, a Dask scheduler and workers as well, and the
#   service sends matrix tiles to them (set CURRENTS_DASK_SCHEDULER below).
x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: currents-service

services:
  currents:
    <<: *image
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - currents-data:/data
    environment:
      CURRENTS_MAX_UPLOAD_MB: "64"
      # CURRENTS_DASK_SCHEDULER: tcp://scheduler:8786   # with --profile cluster
    # PoCL uses as many threads as the CPU allowance (override: CURRENTS_POCL_THREADS)
    cpus: 4
    restart: unless-stopped

  scheduler:
    <<: *image
    profiles: ["cluster"]
    command: ["python3", "-m", "distributed.cli.dask_scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]

  worker:
    <<: *image
    profiles: ["cluster"]
    command: ["currents", "worker", "tcp://scheduler:8786"]
    depends_on: [scheduler]
    deploy:
      replicas: 2
    cpus: 2

volumes:
  currents-data:
