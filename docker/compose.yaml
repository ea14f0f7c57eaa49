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
      - "127.0.0.1:8000:8000"   # published on this machine's loopback only
    networks: [default, cluster]
    volumes:
      - currents-data:/data
    environment:
      CURRENTS_MAX_UPLOAD_MB: "64"
      # CURRENTS_API_KEYS: "a-long-random-key"          # before publishing it beyond loopback
      # CURRENTS_ALLOWED_HOSTS: "shapes.lab.example"    # the names clients reach it by
      # CURRENTS_DASK_SCHEDULER: tcp://scheduler:8786   # with --profile cluster
    # PoCL uses as many threads as the CPU allowance (override: CURRENTS_POCL_THREADS)
    cpus: 4
    restart: unless-stopped

  scheduler:
    <<: *image
    profiles: ["cluster"]
    # on the internal network only: no port published, no way in from outside compose (Dask
    # accepts pickles: see the README for TLS and authentication on real clusters)
    networks: [cluster]
    command: ["python3", "-m", "distributed.cli.dask_scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]

  worker:
    <<: *image
    profiles: ["cluster"]
    networks: [cluster]
    command: ["currents", "worker", "tcp://scheduler:8786"]
    depends_on: [scheduler]
    deploy:
      replicas: 2
    cpus: 2

networks:
  cluster:
    internal: true

volumes:
  currents-data:
