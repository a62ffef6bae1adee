# docker compose -f docker/compose.yaml up --scale worker=2
# Then: docker compose -f docker/compose.yaml exec service ipp token create --role operator --name me
x-ipp-env: &ipp-env
  IPP_DATABASE_URL: postgresql+psycopg://ipp:ipp@postgres:5432/ipp
  IPP_DATA_DIR: /data
  IPP_PROFILE: quick

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: ipp
      POSTGRES_PASSWORD: ipp
      POSTGRES_DB: ipp
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ipp -d ipp"]
      interval: 5s
      timeout: 5s
      retries: 10

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment: *ipp-env
    command: ["ipp", "serve", "--no-worker"]
    ports:
      - "8000:8000"
    volumes:
      - ipp-data:/data
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment: *ipp-env
    command: ["ipp", "worker"]
    volumes:
      - ipp-data:/data  # checkpoints are files; workers and the service share them
    depends_on:
      service:
        condition: service_started

volumes:
  pgdata:
  ipp-data:
