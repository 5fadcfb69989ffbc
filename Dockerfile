# syntax=docker/dockerfile:1
# The grasp service: only the server's dependencies (no torch), the shipped policies baked
# in, a non-root user. Issue 6 adds the healthcheck, worker settings and the compose file.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY client ./client
COPY core ./core
COPY server ./server
COPY trainer ./trainer
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir ./client '.[server]'

FROM python:3.11-slim
COPY --from=build /opt/venv /opt/venv
COPY policies /app/policies
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 MIMICGRASP_POLICIES=/app/policies
USER 10001:10001
EXPOSE 8000
CMD ["mimicgrasp-server", "--host", "0.0.0.0", "--port", "8000"]
