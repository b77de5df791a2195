"""Fixtures for the job tests: a running session worker on the ``db`` database."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from app.jobs.worker import SessionWorker
from app.storage.engine import Database


@pytest.fixture
def worker(db: Database) -> Iterator[SessionWorker]:
    """A started worker whose simulated sessions run in virtual time (``sim_speed=inf``)."""
    w = SessionWorker(db, sim_speed=math.inf)
    w.start()
    yield w
    w.shutdown()
