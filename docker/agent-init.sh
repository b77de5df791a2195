#!/bin/sh
# One-shot set-up of the demo room in compose: register the phantom as agent-attached and
# issue its agent token into the shared volume, once. In a real room the agent's PC has
# no database access: an admin issues the token (`trackqa token issue --agent --phantom
# NAME`) and gives it to the room's agent (TRACKQA_AGENT_TOKEN).
set -eu
: "${TRACKQA_DATABASE_URL:?TRACKQA_DATABASE_URL must be set}"
: "${TRACKQA_AGENT_PHANTOM:?TRACKQA_AGENT_PHANTOM must be set}"
TOKEN_FILE="${TRACKQA_AGENT_TOKEN_FILE:-/run/trackqa-agent/token}"

trackqa db upgrade
python - "$TOKEN_FILE" <<'PY'
import os
import shutil
import sys
from pathlib import Path

from sqlalchemy import select

from app.api.tokens import issue_agent_token
from app.settings import database_url
from app.storage.engine import Database, resolve_url
from app.storage.models import Device, Phantom

token_file = Path(sys.argv[1])
name = os.environ["TRACKQA_AGENT_PHANTOM"]
db = Database(resolve_url(database_url()))
with db.session() as s:
    ph = s.scalars(select(Phantom).where(Phantom.name == name)).first()
    if ph is None:
        ph = Phantom(name=name, port_url=os.environ.get("TRACKQA_AGENT_PORT", ""),
                     attachment="agent")
        s.add(ph)
    device = os.environ.get("TRACKQA_AGENT_DEVICE")
    if device and s.scalars(select(Device).where(Device.name == device)).first() is None:
        s.add(Device(name=device, kind="ir", room=name,
                     tracker_source=os.environ.get("TRACKQA_AGENT_TRACKER", "sim:polaris-like")))
    s.flush()
    if not token_file.exists():
        secret, _ = issue_agent_token(s, ph)
        token_file.parent.mkdir(parents=True, exist_ok=True)
        token_file.write_text(secret + "\n")
        token_file.chmod(0o600)
        shutil.chown(token_file, "trackqa")  # the agent's container user
        print(f"trackqa: agent token for phantom {name!r} written to {token_file}")
    s.commit()
db.dispose()
PY
