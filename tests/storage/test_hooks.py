"""The record rules live on the project's sessionmaker, not on SQLAlchemy's Session class."""

from __future__ import annotations

import subprocess
import sys

import pytest
from sqlalchemy import event
from sqlalchemy.orm import Session

from app.storage import audit, hooks
from app.storage.engine import Database
from app.storage.hooks import ImmutableRowError
from app.storage.models import Base, Device, PoseBlock, QASession

HOOKS = (
    ("before_flush", hooks.refuse_immutable_changes),
    ("before_flush", hooks.refuse_review_changes),
    ("before_flush", audit.collect_added_events),
    ("before_commit", audit.seal_pending),
    ("after_rollback", audit.drop_pending),
)


def test_every_rule_is_on_a_databases_sessionmaker_and_none_on_the_session_class() -> None:
    db = Database("sqlite://")
    try:
        for name, fn in HOOKS:
            assert event.contains(db.sessionmaker, name, fn), fn.__name__
            assert not event.contains(Session, name, fn), fn.__name__
    finally:
        db.dispose()


def test_importing_the_whole_storage_layer_puts_no_listener_on_the_session_class() -> None:
    """In a fresh interpreter, as a library user who imports the models would."""
    code = (
        "import pkgutil, importlib, app.storage as st\n"
        "for m in pkgutil.walk_packages(st.__path__, 'app.storage.'):\n"
        "    importlib.import_module(m.name)\n"
        "from sqlalchemy.orm import Session\n"
        "from sqlalchemy.event.registry import _key_to_collection as reg\n"
        "mine = [k for k in reg if k[0] == id(Session)]\n"
        "print(len(mine))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # A SQLAlchemy internal (the registry) is read here: the public event.contains needs
    # the listener functions, and this must also catch one nobody knows the name of.
    assert out.stdout.strip() == "0", out.stdout + out.stderr


def test_a_session_of_another_sessionmaker_is_left_alone(db: Database) -> None:
    """A session the project did not make (a script's, a library's) does not get the
    project's ORM rules; the database's triggers still hold the records."""
    with db.transaction() as s:
        dev = Device(name="d", kind="ir")
        s.add(dev)
        s.flush()
        sess = QASession(device_id=dev.id, profile_name="srs", profile_version=1)
        s.add(sess)
        s.flush()
        s.add(PoseBlock(session_id=sess.id, index=0, n_frames=0, frames=b""))
    with db.session() as s:
        s.query(PoseBlock).one().n_frames = 5
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
    with Session(db.engine) as s:
        s.query(PoseBlock).one().n_frames = 5
        with pytest.raises(Exception) as ei:
            s.flush()
        assert not isinstance(ei.value, ImmutableRowError)
        assert "never updated" in str(ei.value)  # the trigger's refusal


def test_the_models_module_declares_tables_only() -> None:
    assert Base.metadata.tables
    code = (
        "import app.storage.models, sys\n"
        "print(sorted(m for m in sys.modules if m.startswith('app.storage.')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['app.storage.models', 'app.storage.vocab']", out.stdout
