# syntax=docker/dockerfile:1
# The grasp service for production: only the server's dependencies (no torch, no build
# tools in the final stage), the shipped policies baked in, a non-root numeric user. The
# apt packages are left unpinned (DL3008) on purpose: the compiler only builds, and the
# slim image's own Debian release decides which gcc that is.
# The install commands below are the ones tests/test_deploy.py runs in a fresh venv.

FROM python:3.11-slim AS build
WORKDIR /src
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# A C compiler for the core's one extension (mimicgrasp.core._step); the final stage has none.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml setup.py README.md ./
COPY client/mimicgrasp/wire ./client/mimicgrasp/wire
COPY core ./core
COPY server ./server
COPY trainer ./trainer
# One install: the main distribution carries the wire contract (client/mimicgrasp/wire) too.
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install '.[server]'

FROM python:3.11-slim
COPY --from=build /opt/venv /opt/venv
COPY policies /app/policies
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MIMICGRASP_POLICIES=/app/policies \
    MIMICGRASP_HOST=0.0.0.0 \
    MIMICGRASP_PORT=8000
WORKDIR /app
# The mesh store's mount point, the server's user's: a named volume mounted here takes this
# owner (docs/DEPLOY.md "Mesh store").
RUN mkdir -p /var/lib/mimicgrasp/objects && chown 10001:10001 /var/lib/mimicgrasp/objects
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"]
CMD ["mimicgrasp-server"]
