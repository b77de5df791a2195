#!/bin/sh
# Container start-up: wait for the database, apply the migrations, then serve.
# Extra arguments go to `trackqa serve` (e.g. --demo).
set -eu

: "${TRACKQA_DATABASE_URL:?TRACKQA_DATABASE_URL must be set}"
WAIT_S="${TRACKQA_DB_WAIT_S:-60}"

echo "trackqa: waiting up to ${WAIT_S} s for the database..."
python - "$WAIT_S" <<'PY'
import sys
import time

from sqlalchemy import text

from app.settings import database_url
from app.storage.engine import make_engine, resolve_url

deadline = time.monotonic() + float(sys.argv[1])
engine = make_engine(resolve_url(database_url()))
last = None
while True:
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        break
    except Exception as exc:  # the database is still starting
        last = exc
        if time.monotonic() > deadline:
            print(f"trackqa: database not reachable: {type(last).__name__}: {last}", file=sys.stderr)
            sys.exit(1)
        time.sleep(1)
engine.dispose()
print("trackqa: database is up")
PY

echo "trackqa: applying migrations"
trackqa db upgrade

exec trackqa serve --host "${TRACKQA_HOST:-0.0.0.0}" --port "${TRACKQA_PORT:-8000}" "$@"
