# Prefect server (+ Postgres), a Dask scheduler and workers, a Prefect worker and a MinIO S3-compatible store.
#   docker compose -f infra/docker-compose.yml up -d --scale dask-worker=4
# Prefect UI: http://localhost:4200   Dask dashboard: http://localhost:8787   MinIO console: http://localhost:9001
# Secrets (GSV key, MinIO password, bundle key) come from the environment / an .env file, never from this file.
name: spotter

x-spotter-env: &spotter-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  DASK_TEMPORARY_DIRECTORY: /tmp/dask
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-spotter}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
  GSV_API_KEY: ${GSV_API_KEY:-}

services:
  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: prefect
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect"]
      interval: 5s
      retries: 10

  prefect-server:
    image: prefecthq/prefect:3.9.4-python3.11
    command: prefect server start --host 0.0.0.0 --port 4200
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    ports: ["4200:4200"]
    depends_on:
      postgres: {condition: service_healthy}

  dask-scheduler:
    image: spotter-worker
    build: {context: .., dockerfile: infra/Dockerfile.worker}
    command: dask scheduler --host 0.0.0.0 --port 8786 --dashboard-address :8787
    environment: *spotter-env
    ports: ["8786:8786", "8787:8787"]

  dask-worker:
    image: spotter-worker
    command: dask worker tcp://dask-scheduler:8786 --nthreads 1 --memory-limit 6GiB
    environment: *spotter-env
    volumes: [spotter-data:/data]
    depends_on: [dask-scheduler, prefect-server]

  prefect-worker:
    image: spotter-worker
    command: >
      sh -c "prefect work-pool create spotter --type process --overwrite &&
             prefect worker start --pool spotter"
    environment: *spotter-env
    volumes: [spotter-data:/data]
    depends_on: [prefect-server, dask-scheduler]

  minio:
    image: minio/minio:latest
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-spotter}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    ports: ["9000:9000", "9001:9001"]
    volumes: [minio-data:/data]

volumes:
  postgres-data:
  minio-data:
  spotter-data:
