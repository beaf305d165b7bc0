# tubecast service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t tubecast:local .
# BASE is pinned by tag; where registries are out of reach, pass a local
# Debian bookworm image with python3 and python3-venv (see docker/test).
ARG BASE=python:3.11.11-slim-bookworm

FROM ${BASE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY client ./client
COPY service ./service
# zenoh pinned to the router's release (compose.yaml): the 1.10.2 notes of docs/reliability.md hold
RUN python3 -m venv /opt/tubecast \
    && /opt/tubecast/bin/pip install --no-cache-dir ".[service]" "eclipse-zenoh==1.10.2"

FROM ${BASE}
LABEL org.opencontainers.image.title="tubecast" \
      org.opencontainers.image.description="Intent-aware GP tubes and exact collision checks over zenoh"
COPY --from=build /opt/tubecast /opt/tubecast
ENV PATH=/opt/tubecast/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    TUBECAST_LISTEN=tcp/0.0.0.0:7447 \
    TUBECAST_ZID_FILE=/tmp/tubecast.zid \
    TUBECAST_METRICS_HOST=0.0.0.0 \
    NUMBA_CACHE_DIR=/opt/numba-cache
# Compile the numba kernels once here (≈ 25 s), not at every start. The cache is
# this CPU's: on another model a replica compiles at each start (≈ 40 s, hence the
# start period). Another user, or a read-only root, gets a private copy of it.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin tubecast \
    && python3 -c "from tubecast.service.predictor import warm_up; warm_up()" \
    && chown -R 10001 /opt/numba-cache
USER 10001
# Mount configs here: their relative paths (users.txt, certificates) start here.
WORKDIR /etc/tubecast
# 9464: Prometheus metrics, served when TUBECAST_METRICS_PORT=9464 is set
EXPOSE 7447 9464
# Ask the service itself: succeed only when this replica answers Status.
HEALTHCHECK --interval=10s --timeout=8s --start-period=90s --retries=3 \
    CMD ["tubecast", "status", "--self", "--timeout", "3"]
ENTRYPOINT ["tubecast", "serve"]
