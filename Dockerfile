# syntax=docker/dockerfile:1
# Production image. Today it carries the simulation core; the grasp service (issue 4) adds
# its server entry point and the deployment issue (6) hardens it (healthcheck, workers).
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY core ./core
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir .

FROM python:3.11-slim
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1
USER 10001:10001
CMD ["python", "-c", "import mimicgrasp.core.rollout; print('mimicgrasp core ready')"]
