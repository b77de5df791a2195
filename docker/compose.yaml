# trackqa with PostgreSQL. From the repository root:
#   TRACKQA_DB_PASSWORD=... docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml logs trackqa    # shows the first login URL
name: trackqa

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: trackqa
      POSTGRES_PASSWORD: ${TRACKQA_DB_PASSWORD:?set TRACKQA_DB_PASSWORD}
      POSTGRES_DB: trackqa
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U trackqa -d trackqa"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  trackqa:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      TRACKQA_DATABASE_URL: postgresql+psycopg://trackqa:${TRACKQA_DB_PASSWORD:?set TRACKQA_DB_PASSWORD}@db:5432/trackqa
      # The URL browsers use; the printed login link is built from it.
      TRACKQA_BASE_URL: ${TRACKQA_BASE_URL:-http://127.0.0.1:8000}
      # uvicorn worker processes; sessions run in whichever one holds the phantom's lease.
      TRACKQA_WORKERS: ${TRACKQA_WORKERS:-4}
      # Connections per worker: keep workers x (pool + overflow) below PostgreSQL's
      # max_connections (100 by default).
      TRACKQA_DB_POOL_SIZE: ${TRACKQA_DB_POOL_SIZE:-5}
      TRACKQA_DB_MAX_OVERFLOW: ${TRACKQA_DB_MAX_OVERFLOW:-10}
    # Published on the host's loopback only; put an HTTPS reverse proxy in front for a
    # hospital network (and set TRACKQA_COOKIE_SECURE=true).
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      db:
        condition: service_healthy
    # A serial phantom (see README.md):
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0
    # group_add:
    #   - dialout
    restart: unless-stopped

volumes:
  pgdata:
