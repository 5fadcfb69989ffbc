name: mimicgrasp

services:
  grasp:
    build:
      context: .
    volumes:
      - objects:/var/lib/mimicgrasp/objects
    environment:
      MIMICGRASP_MAX_QUEUE: "16"
      # Uploaded meshes (docs/DEPLOY.md "Mesh store"): one named volume, shared by the replicas.
      MIMICGRASP_OBJECTS_DIR: /var/lib/mimicgrasp/objects
    restart: unless-stopped
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    deploy:
      replicas: 6
      resources:
        limits:
          cpus: "1"
          memory: 1G
    expose:
      - '8000'
    read_only: true
    # Longer than the server's graceful shutdown (20 s: in-flight grasps finish first).
    stop_grace_period: 30s
    tmpfs:
      - /tmp

  proxy:
    image: nginx:1.27-alpine
    depends_on:
      grasp:
        condition: service_healthy
    volumes:
      - ./deploy/nginx/nginx.conf:/etc/nginx/nginx.conf:ro
      - ./deploy/nginx/proxy.conf:/etc/nginx/proxy.conf:ro
    ports:
      - '127.0.0.1:8080:8080'
    restart: unless-stopped
    read_only: true
    stop_grace_period: 30s
    tmpfs:
      - /tmp

volumes:
  objects: {}
