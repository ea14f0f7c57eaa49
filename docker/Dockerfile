# currents-service: the HTTP service with its OpenCL CPU device.
#
#   docker build -f docker/Dockerfile -t currents-service .
#   docker run -p 8000:8000 -v currents-data:/data --cpus 4 currents-service
#
# BASE_IMAGE must be Debian bookworm with python3 (>= 3.10), venv and pip: the runtime
# installs Debian's PoCL (3.1, LLVM 15), which compiles the kernels for AVX-512 and measured
# about 20% faster than PyPI's PoCL 3.0 (README, "OpenCL devices"); PyPI's stays installed
# as the fallback.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
# a CA bundle for pip when the build runs behind a TLS-inspecting proxy (see test-image.sh)
ARG PIP_CERT=
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_ROOT_USER_ACTION=ignore
RUN python3 -m venv /opt/currents
COPY pyproject.toml README.md /src/
COPY service /src/service
COPY kernels /src/kernels
RUN if [ -n "$PIP_CERT" ]; then export PIP_CERT; else unset PIP_CERT; fi \
 && /opt/currents/bin/pip install --upgrade pip \
 && /opt/currents/bin/pip install '/src[pocl,cluster]'

FROM ${BASE_IMAGE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends pocl-opencl-icd \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin currents \
 && mkdir -p /data \
 && chown -R currents /data
COPY --from=build /opt/currents /opt/currents
ENV PATH=/opt/currents/bin:$PATH \
    CURRENTS_DATA_DIR=/data \
    CURRENTS_HOST=0.0.0.0 \
    CURRENTS_PORT=8000 \
    PYTHONUNBUFFERED=1
# the PoCL thread count follows the container's CPU allowance (cgroup cpu.max) unless
# CURRENTS_POCL_THREADS is set; PoCL's built kernels are kept on the volume (/data/kernel-cache)
USER currents
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
CMD ["currents", "serve"]
