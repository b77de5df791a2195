"""Users, their API tokens and password sign-in: the data access behind ``/users``,
``/tokens`` and ``POST /auth/login``.

Passwords are hashed with argon2id (``argon2-cffi``'s :class:`~argon2.PasswordHasher`,
the Password Hashing Competition winner, with its RFC 9106 defaults); only the hash is
stored. A failed sign-in takes the same path whether the user exists, has no password or
is disabled: one argon2 verification, against a dummy hash when there is nothing real to
check, so the answer's timing does not tell which names exist.

Failed attempts are rows of ``login_attempts``, so the rate limit is counted in the
database and holds across every worker process: after :data:`MAX_FAILURES_PER_USER`
failures for one user name, or :data:`MAX_FAILURES_PER_CLIENT` from one client address,
within :data:`WINDOW`, further attempts are refused (429) until the window has passed.
A successful sign-in clears the user name's count.

Like the repository, every function takes a Session, flushes and never commits.
"""

from __future__ import annotations

import datetime as dt
from functools import lru_cache
from typing import Any

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.storage import repository as repo
from app.storage.audit import audit
from app.storage.models import ApiToken, LoginAttempt, User, utcnow
from app.storage.vocab import Role

ROLES = tuple(str(r) for r in Role)
MIN_PASSWORD_CHARS = 10
MAX_PASSWORD_CHARS = 200
WINDOW = dt.timedelta(minutes=15)
MAX_FAILURES_PER_USER = 5
MAX_FAILURES_PER_CLIENT = 30

_hasher = PasswordHasher()


@lru_cache(maxsize=1)
def _dummy_hash() -> str:
    """A hash of nothing anyone knows, verified when there is no real hash to check."""
    return _hasher.hash("trackqa: no such user, no password set")


class LoginRefusedError(Exception):
    """A refused password sign-in; ``reason`` is for the audit log only, never the client."""

    def __init__(self, reason: str, user: User | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.user = user


class TooManyAttemptsError(Exception):
    def __init__(self, retry_after_s: int, scope: str) -> None:
        super().__init__(f"too many failed sign-ins for this {scope}")
        self.retry_after_s = retry_after_s
        self.scope = scope


# --------------------------------------------------------------------------- users


def list_users(s: Session, *, limit: int = 100, offset: int = 0) -> repo.Page:
    return repo.page(s, select(User), User.name, limit, offset, tiebreak=User.id)


def find_user(s: Session, name: str) -> User | None:
    return s.scalars(select(User).where(User.name == name)).first()


def create_user(s: Session, name: str, role: str, *, by_id: int | None) -> User:
    if role not in ROLES:
        raise repo.InvalidError(f"role must be one of {', '.join(ROLES)}")
    if find_user(s, name) is not None:
        raise repo.ConflictError(f"user {name!r} already exists")
    user = User(name=name, role=role, active=True)
    s.add(user)
    s.flush()
    audit(s, "user.create", "user", user.id, user_id=by_id, detail={"name": name, "role": role})
    return user


def update_user(s: Session, user: User, changes: dict[str, Any], *, by: User) -> User:
    """Change a role, the active flag or ``may_approve_own``. An admin may not demote or
    disable themselves (nobody could undo it). A disabled user's tokens and cookies are
    refused from the next request on: every request reads ``users.active``."""
    if user.id == by.id and (
        changes.get("active") is False or changes.get("role", user.role) != user.role
    ):
        raise repo.ConflictError("you cannot demote or disable yourself")
    if "role" in changes and changes["role"] not in ROLES:
        raise repo.InvalidError(f"role must be one of {', '.join(ROLES)}")
    diff = {k: [getattr(user, k), v] for k, v in changes.items() if getattr(user, k) != v}
    for key, value in changes.items():
        setattr(user, key, value)
    s.flush()
    if diff:
        audit(s, "user.update", "user", user.id, user_id=by.id, detail={"changes": diff})
    return user


def check_password_rules(password: str, user_name: str = "") -> None:
    if not isinstance(password, str) or len(password) < MIN_PASSWORD_CHARS:
        raise repo.InvalidError(f"a password has at least {MIN_PASSWORD_CHARS} characters")
    if len(password) > MAX_PASSWORD_CHARS:
        raise repo.InvalidError(f"a password has at most {MAX_PASSWORD_CHARS} characters")
    if user_name and password.strip().lower() == user_name.strip().lower():
        raise repo.InvalidError("the password must not be the user name")


def set_password(s: Session, user: User, password: str | None, *, by_id: int | None) -> None:
    """Set (or, with None, remove) a user's password; audited without the hash."""
    if password is None:
        user.password_hash = None
    else:
        check_password_rules(password, user.name)
        user.password_hash = _hasher.hash(password)
    user.password_changed_at = utcnow()
    s.flush()
    action = "user.password_clear" if password is None else "user.password_set"
    audit(s, action, "user", user.id, user_id=by_id, detail={"name": user.name})


# --------------------------------------------------------------------------- sign-in


def _failures(s: Session, column: Any, value: str, since: dt.datetime) -> tuple[int, Any]:
    q = select(func.count(), func.min(LoginAttempt.at)).where(
        column == value, LoginAttempt.success.is_(False), LoginAttempt.at > since
    )
    n, first = s.execute(q).one()
    return int(n or 0), first


def _check_rate(s: Session, username: str, client: str | None, now: dt.datetime) -> None:
    since = now - WINDOW
    last_ok = s.scalar(
        select(func.max(LoginAttempt.at)).where(
            LoginAttempt.username == username, LoginAttempt.success.is_(True)
        )
    )
    if last_ok is not None and last_ok > since:
        since = last_ok
    checks: list[tuple[Any, str, int, str, dt.datetime]] = [
        (LoginAttempt.username, username, MAX_FAILURES_PER_USER, "user name", since)
    ]
    if client:
        checks.append(
            (LoginAttempt.client, client, MAX_FAILURES_PER_CLIENT, "address", now - WINDOW)
        )
    for column, value, limit, scope, start in checks:
        n, first = _failures(s, column, value, start)
        if n >= limit:
            if first is not None and first.tzinfo is None:
                first = first.replace(tzinfo=dt.UTC)
            wait = (first + WINDOW - now).total_seconds() if first is not None else 60
            raise TooManyAttemptsError(max(1, int(wait) + 1), scope)


def record_attempt(s: Session, username: str, client: str | None, success: bool) -> None:
    s.add(LoginAttempt(username=username[:100], client=(client or None) and client[:64],
                       at=utcnow(), success=success))  # fmt: skip
    s.flush()


def password_login(s: Session, username: str, password: str, client: str | None) -> User:
    """The user whose name and password these are, or :class:`LoginRefusedError` /
    :class:`TooManyAttemptsError`. The caller records the attempt (:func:`record_attempt`)
    and commits it even when the sign-in is refused."""
    now = utcnow()
    _check_rate(s, username, client, now)
    user = find_user(s, username)
    stored = user.password_hash if user is not None and user.password_hash else None
    try:
        ok: bool = _hasher.verify(stored or _dummy_hash(), password)
    except (VerificationError, InvalidHashError):
        ok = False
    if user is None:
        raise LoginRefusedError("no such user")
    if stored is None or not ok:
        raise LoginRefusedError("no password set" if stored is None else "wrong password", user)
    if not user.active:
        raise LoginRefusedError("the user is disabled", user)
    if _hasher.check_needs_rehash(stored):
        user.password_hash = _hasher.hash(password)
    return user


# --------------------------------------------------------------------------- tokens


def list_tokens(
    s: Session,
    *,
    user_id: int | None = None,
    include_revoked: bool = False,
    limit: int = 100,
    offset: int = 0,
) -> repo.Page:
    q = select(ApiToken).where(ApiToken.kind == "api")
    if user_id is not None:
        q = q.where(ApiToken.user_id == user_id)
    if not include_revoked:
        q = q.where(ApiToken.revoked_at.is_(None))
    return repo.page(s, q, ApiToken.id, limit, offset)


def revoke_token(s: Session, tok: ApiToken, *, by_id: int | None) -> None:
    if tok.revoked_at is not None:
        return
    tok.revoked_at = utcnow()
    s.flush()
    audit(s, "token.revoke", "token", tok.id, user_id=by_id, detail={"user_id": tok.user_id})


def revoke_cookies(s: Session, user: User) -> int:
    """End every browser session of ``user`` (used when a password changes)."""
    now = utcnow()
    toks = s.scalars(
        select(ApiToken).where(
            ApiToken.user_id == user.id, ApiToken.kind == "cookie", ApiToken.revoked_at.is_(None)
        )
    ).all()
    for tok in toks:
        tok.revoked_at = now
    s.flush()
    return len(toks)
