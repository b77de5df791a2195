"""app/storage/users.py on both engines: the failure path of a password sign-in does the
same work whatever the reason, and the rate limit is counted from the database."""

from __future__ import annotations

import datetime as dt

import pytest
from argon2 import PasswordHasher

from app.storage import repository as repo
from app.storage import users as store
from app.storage.engine import Database
from app.storage.models import LoginAttempt, User, utcnow

PASSWORD = "a long enough secret"


class CountingHasher(PasswordHasher):
    def __init__(self) -> None:
        super().__init__()
        self.verified: list[str] = []

    def verify(self, hash: str | bytes, password: str | bytes) -> bool:
        self.verified.append(str(hash))
        return super().verify(hash, password)


@pytest.fixture
def hasher(monkeypatch: pytest.MonkeyPatch) -> CountingHasher:
    h = CountingHasher()
    monkeypatch.setattr(store, "_hasher", h)
    return h


def _users(db: Database) -> None:
    with db.transaction() as s:
        for name, active in (("ann", True), ("bob", False), ("cy", True)):
            s.add(User(name=name, role="operator", active=active))
        s.flush()
        for name in ("ann", "bob"):
            store.set_password(s, store.find_user(s, name), PASSWORD, by_id=None)


@pytest.mark.parametrize(
    ("name", "password", "reason"),
    [
        ("ann", "wrong guess!!", "wrong password"),
        ("nobody", PASSWORD, "no such user"),
        ("cy", PASSWORD, "no password set"),
        ("bob", PASSWORD, "the user is disabled"),
    ],
)
def test_every_failure_runs_one_argon2_verification(
    db: Database, hasher: CountingHasher, name: str, password: str, reason: str
) -> None:
    _users(db)
    with db.transaction() as s, pytest.raises(store.LoginRefusedError) as err:
        store.password_login(s, name, password, "10.0.0.1")
    assert err.value.reason == reason
    assert len(hasher.verified) == 1 and hasher.verified[0].startswith("$argon2id$")
    with db.transaction() as s:
        assert store.password_login(s, "ann", PASSWORD, None).name == "ann"


def test_the_limit_counts_rows_and_expires_with_the_window(db: Database) -> None:
    _users(db)
    old = utcnow() - store.WINDOW - dt.timedelta(seconds=5)
    with db.transaction() as s:
        # Failures from before the window do not count ...
        for _ in range(10):
            s.add(LoginAttempt(username="ann", client="10.0.0.9", at=old, success=False))
    with db.transaction() as s:
        assert store.password_login(s, "ann", PASSWORD, "10.0.0.9").name == "ann"
    with db.transaction() as s:
        for _ in range(store.MAX_FAILURES_PER_USER):
            store.record_attempt(s, "ann", "10.0.0.9", success=False)
    # ... recent ones do, in any session that reads the table.
    with db.transaction() as s, pytest.raises(store.TooManyAttemptsError) as err:
        store.password_login(s, "ann", PASSWORD, "10.0.0.9")
    assert err.value.scope == "user name"
    assert 0 < err.value.retry_after_s <= store.WINDOW.total_seconds() + 1


def test_many_names_from_one_address_are_limited_too(db: Database) -> None:
    _users(db)
    with db.transaction() as s:
        for i in range(store.MAX_FAILURES_PER_CLIENT):
            store.record_attempt(s, f"guess{i}", "10.0.0.7", success=False)
    with db.transaction() as s:
        with pytest.raises(store.TooManyAttemptsError) as err:
            store.password_login(s, "ann", PASSWORD, "10.0.0.7")
        assert err.value.scope == "address"
        assert store.password_login(s, "ann", PASSWORD, "10.0.0.8").name == "ann"


def test_password_rules(db: Database) -> None:
    _users(db)
    with db.transaction() as s:
        ann = store.find_user(s, "ann")
        for bad in ("short", "x" * 201, "ann" + " " * 8, "ANN"):
            with pytest.raises(repo.InvalidError):
                store.set_password(s, ann, bad, by_id=None)
        store.set_password(s, ann, None, by_id=None)
        assert ann.password_hash is None
    with db.transaction() as s, pytest.raises(store.LoginRefusedError, match="no password set"):
        store.password_login(s, "ann", PASSWORD, None)
