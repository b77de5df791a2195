"""``trackqa audit verify`` against a database tampered with by a superuser.

The attacker switches the protection off first (drops the triggers on SQLite, disables
them on PostgreSQL), then edits, deletes or inserts audit events or edits a result; the
command, run as its own process, must exit 1 and name the event. An intact log exits 0
with the count.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text

from app.storage import repository as repo
from app.storage.audit import event_hash
from app.storage.engine import Database
from app.storage.models import AuditEvent
from tests.storage.test_records import _events, _seed

REPO = Path(__file__).resolve().parents[2]
TRACKQA = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


def _attacker(db: Database, *statements: str | tuple[str, dict[str, Any]]) -> None:
    """Run SQL as a superuser who first switches the protection off."""
    with db.engine.begin() as conn:
        if db.dialect == "postgresql":
            for t in ("audit_events", "analysis_results"):
                conn.execute(text(f"ALTER TABLE {t} DISABLE TRIGGER ALL"))
        else:
            names = conn.execute(text("SELECT name FROM sqlite_master WHERE type = 'trigger'"))
            for (name,) in list(names):
                conn.execute(text(f"DROP TRIGGER {name}"))
        for st in statements:
            sql, params = (st, {}) if isinstance(st, str) else st
            conn.execute(text(sql), params)


def _verify(url: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*TRACKQA, "audit", "verify", "--db", url],
        capture_output=True, text=True, timeout=120, cwd=REPO,
        env={**os.environ, "TRACKQA_DATABASE_URL": ""},
    )  # fmt: skip


def _ten_events(db: Database) -> list[int]:
    for i in range(10):
        with db.transaction() as s:
            repo.audit(s, "device.update", "device", 1, detail={"i": i})
    return [e.id for e in _events(db)]


def test_audit_verify_passes_an_intact_log(db: Database) -> None:
    ids = _ten_events(db)
    _seed(db)  # results and their events too
    n = len(_events(db))
    out = _verify(db.url)
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"intact: {n} event(s)" in out.stdout and len(ids) == 10
    assert "results intact: 2 document(s)" in out.stdout


@pytest.mark.parametrize(
    ("attack", "problem"),
    [
        ("edit", "edited"),
        ("delete", "deleted"),
        ("insert", "inserted"),
        ("insert_first", "inserted"),
        ("raw", "unsealed"),
    ],
)
def test_audit_verify_names_the_tampered_event(db: Database, attack: str, problem: str) -> None:
    ids = _ten_events(db)
    victim = ids[4]
    events = {e.id: e for e in _events(db)}
    if attack == "edit":
        _attacker(db, f"UPDATE audit_events SET detail = '{{\"i\": 99}}' WHERE id = {victim}")
        expected = f"BROKEN at event {victim} (edited)"
    elif attack == "delete":
        _attacker(db, f"DELETE FROM audit_events WHERE id = {victim}")
        expected = f"between {victim - 1} and {victim + 1} were deleted (missing id {victim})"
    elif attack in ("insert", "insert_first"):
        # A well-formed event, correctly hashed and linked to the one before it, slipped
        # in: after event 3 (the attacker renumbered the later ones to make room), or
        # before the first. The next event's link skips over it.
        src = events[ids[2]] if attack == "insert" else None
        if src is not None:
            _attacker(db, f"UPDATE audit_events SET id = id + 1000 WHERE id > {src.id}")
        forged = AuditEvent(
            id=src.id + 1 if src is not None else 0, at=events[ids[0]].at, user_id=None,
            action="forged", entity="device", entity_id="1", detail={},
            prev_hash=src.hash if src is not None else None,
        )  # fmt: skip
        forged.hash = event_hash(forged)
        _attacker(
            db,
            (
                "INSERT INTO audit_events (id, at, action, entity, entity_id, detail, "
                "prev_hash, hash) VALUES (:id, :at, 'forged', 'device', '1', '{}', :p, :h)",
                {
                    "id": forged.id,
                    "at": forged.at if db.dialect == "postgresql" else
                    forged.at.replace(tzinfo=None).strftime("%Y-%m-%d %H:%M:%S.%f"),
                    "p": forged.prev_hash,
                    "h": forged.hash,
                },
            ),
        )  # fmt: skip
        victim = forged.id
        expected = f"BROKEN at event {victim} (inserted)"
    else:
        _attacker(
            db,
            f"INSERT INTO audit_events (id, at, action, entity, detail) VALUES ({ids[-1] + 1},"
            " '2026-01-01 00:00:00', 'forged', 'user', '{}')",
        )
        victim = ids[-1] + 1
        expected = f"BROKEN at event {victim} (unsealed)"
    out = _verify(db.url)
    assert out.returncode == 1, out.stdout + out.stderr
    assert expected in out.stdout, out.stdout
    assert problem in out.stdout


def test_audit_verify_names_an_edited_result(db: Database) -> None:
    ids = _seed(db)
    assert _verify(db.url).returncode == 0
    _attacker(
        db,
        'UPDATE analysis_results SET document = \'{"verdict": {"status": "ok"}}\' '
        f"WHERE id = {ids['first']}",
    )
    out = _verify(db.url)
    assert out.returncode == 1
    assert f"result {ids['first']} was edited" in out.stdout, out.stdout
