"""Fixtures for the REST API tests: a real app over the ``db_url`` database (SQLite and
PostgreSQL), a TestClient, and one bearer token per role."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.api.tokens import issue_token
from app.settings import Settings
from app.storage.db import Database
from app.storage.models import ROLES, User


@dataclass
class Api:
    client: TestClient
    tokens: dict[str, str]
    users: dict[str, int]
    db: Database

    def h(self, role: str = "admin", **extra: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}", **extra}

    def get(self, path: str, role: str = "admin", **kw: object):
        return self.client.get(path, headers=self.h(role), **kw)

    def post(self, path: str, role: str = "admin", **kw: object):
        headers = {**self.h(role), **kw.pop("headers", {})}  # type: ignore[dict-item]
        return self.client.post(path, headers=headers, **kw)

    def patch(self, path: str, role: str = "admin", **kw: object):
        return self.client.patch(path, headers=self.h(role), **kw)

    def delete(self, path: str, role: str = "admin", **kw: object):
        return self.client.delete(path, headers=self.h(role), **kw)


def make_tokens(db: Database) -> tuple[dict[str, str], dict[str, int]]:
    tokens: dict[str, str] = {}
    users: dict[str, int] = {}
    with db.session() as s:
        for role in ROLES:
            u = User(name=f"{role}-user", role=role, active=True)
            s.add(u)
            s.flush()
            tokens[role], _ = issue_token(s, u, kind="api", name="test")
            users[role] = u.id
        s.commit()
    return tokens, users


def api_for(settings: Settings) -> Iterator[Api]:
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        tokens, users = make_tokens(app.state.db)
        yield Api(client=client, tokens=tokens, users=users, db=app.state.db)


@pytest.fixture
def api(db_url: str) -> Iterator[Api]:
    """The API without the session worker (catalogue, auth, imports, results)."""
    yield from api_for(Settings(database_url=db_url, start_worker=False))


@pytest.fixture
def api_worker(db_url: str) -> Iterator[Api]:
    """The API with its background worker and fast simulated hardware."""
    yield from api_for(Settings(database_url=db_url, sim_speed=200.0, demo=False))
