"""Fixtures for the REST API tests: a real app over the ``db_url`` database (SQLite and
PostgreSQL), a TestClient, and one bearer token per role."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.api import create_app
from app.api.tokens import issue_token
from app.settings import Settings
from app.storage.engine import Database
from app.storage.models import User
from app.storage.vocab import Role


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
        for role in tuple(Role):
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
    """A live server with its worker; simulated hardware skips every wait (virtual time)."""
    yield from live_api_for(create_app(Settings(database_url=db_url, sim_speed=math.inf)))


def live_api_for(app: FastAPI) -> Iterator[Api]:
    """The app served by uvicorn on a free local port, driven by a real httpx client.

    Unlike the TestClient, which buffers a whole response, this streams: a test can act
    while it reads a session's event stream.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as client:
            for _ in range(200):
                if server.started:
                    break
                time.sleep(0.05)
            assert server.started, "uvicorn did not start"
            tokens, users = make_tokens(app.state.db)
            yield Api(client=client, tokens=tokens, users=users, db=app.state.db)  # type: ignore[arg-type]
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()


@pytest.fixture
def api_paced(db_url: str) -> Iterator[Api]:
    """A live server whose simulated hardware runs 20x faster than real time, so a
    daily-quick session lasts about ten seconds and can be caught while it runs."""
    yield from live_api_for(create_app(Settings(database_url=db_url, sim_speed=20.0)))
