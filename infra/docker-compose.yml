# Prefect server (+ Postgres), a Dask scheduler and workers, a one-shot `prefect deploy`, a Prefect worker and a
# MinIO S3-compatible store (docs/operations.md, "Beyond one machine"). From the repository root:
#   export POSTGRES_PASSWORD=... MINIO_ROOT_PASSWORD=... SPOTTER_GSV_KEY=...
#   docker compose -f infra/docker-compose.yml up -d --build --scale dask-worker=4
# Prefect UI: http://localhost:4200   Dask dashboard: http://localhost:8787   MinIO console: http://localhost:9001
# (published on 127.0.0.1 only). Secrets come from the environment / an .env file, never from this file. Bundles
# and `spotter serve` are signed by the catalog's TUF repository: run `spotter keys init` once on the catalog
# (docs/devices.md); its online keys stay in /data/catalog/.tuf-keys, the root key offline, outside the stack.
name: spotter

x-spotter-env: &spotter-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  DASK_TEMPORARY_DIRECTORY: /tmp/dask
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-spotter}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
  SPOTTER_GSV_KEY: ${SPOTTER_GSV_KEY:-}
  SPOTTER_CATALOG: /data/catalog
  SPOTTER_BUNDLE_OUT: /data/bundles/latest.bundle
  SPOTTER_DASK_ADDRESS: tcp://dask-scheduler:8786

services:
  postgres:
    image: postgres:16.4-alpine
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: prefect
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  prefect-server:
    image: prefecthq/prefect:3.9.8-python3.11
    command: prefect server start --host 0.0.0.0 --port 4200
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    ports: ["127.0.0.1:4200:4200"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:4200/api/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 20s
    restart: unless-stopped
    depends_on:
      postgres: {condition: service_healthy}

  dask-scheduler:
    image: spotter-worker
    build: {context: .., dockerfile: infra/Dockerfile.worker}
    command: dask scheduler --host 0.0.0.0 --port 8786 --dashboard-address :8787
    environment: *spotter-env
    ports: ["127.0.0.1:8786:8786", "127.0.0.1:8787:8787"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8787/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  dask-worker:
    image: spotter-worker
    command: dask worker tcp://dask-scheduler:8786 --nthreads 1 --memory-limit 6GiB
    environment: *spotter-env
    volumes: [spotter-data:/data]
    restart: unless-stopped
    depends_on:
      dask-scheduler: {condition: service_healthy}
      prefect-server: {condition: service_healthy}

  # One-shot: create the work pool and register prefect.yaml's deployments, then exit.
  prefect-deploy:
    image: spotter-worker
    working_dir: /opt/spotter
    command: sh -c "prefect work-pool create spotter --type process --overwrite && prefect deploy --all"
    environment: *spotter-env
    restart: "no"
    depends_on:
      prefect-server: {condition: service_healthy}

  prefect-worker:
    image: spotter-worker
    working_dir: /opt/spotter
    command: prefect worker start --pool spotter --type process
    environment: *spotter-env
    volumes: [spotter-data:/data]
    restart: unless-stopped
    depends_on:
      prefect-server: {condition: service_healthy}
      prefect-deploy: {condition: service_completed_successfully}
      dask-scheduler: {condition: service_healthy}

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-spotter}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    ports: ["127.0.0.1:9000:9000", "127.0.0.1:9001:9001"]
    volumes: [minio-data:/data]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

volumes:
  postgres-data:
  minio-data:
  spotter-data:
