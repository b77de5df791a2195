"""Issuing tokens, and the Jupyter-style first login.

On every start, while no admin has ever logged in through the browser, ``trackqa serve``
ensures an ``admin`` user exists and issues it a fresh one-time login token (older unused
ones are revoked), printed as ``http://HOST:PORT/?token=...``. The page trades it at
``POST /api/v1/auth/login`` for an HttpOnly session cookie. Once an admin has logged in,
later starts print no token: new users and tokens come from ``trackqa user add`` or the
admin API.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.api.deps import hash_token, new_token_secret
from app.storage.audit import audit
from app.storage.models import ApiToken, AuditEvent, User, utcnow

BOOTSTRAP_ADMIN = "admin"
#: A printed login URL stays valid this long (it is also single-use).
LOGIN_TOKEN_TTL = dt.timedelta(days=7)


def issue_token(
    db: Session,
    user: User,
    kind: str = "api",
    name: str | None = None,
    expires_at: dt.datetime | None = None,
    one_time: bool = False,
) -> tuple[str, ApiToken]:
    """Create a token for ``user``; returns the secret (shown once) and the stored row."""
    secret = new_token_secret()
    tok = ApiToken(
        user_id=user.id,
        token_hash=hash_token(secret),
        prefix=secret[:12],
        kind=kind,
        name=name,
        expires_at=expires_at,
        one_time=one_time,
    )
    db.add(tok)
    db.flush()
    return secret, tok


def admin_has_logged_in(db: Session) -> bool:
    q = (
        select(AuditEvent.id)
        .join(User, User.id == AuditEvent.user_id)
        .where(AuditEvent.action == "auth.login", User.role == "admin")
        .limit(1)
    )
    return db.scalars(q).first() is not None


def bootstrap_login(db: Session) -> str | None:
    """The one-time login secret to print, or None once an admin has logged in.

    Creates the ``admin`` user on an empty database. Commits.
    """
    if admin_has_logged_in(db):
        return None
    admin = db.scalars(select(User).where(User.name == BOOTSTRAP_ADMIN)).first()
    if admin is None:
        admin = User(name=BOOTSTRAP_ADMIN, role="admin", active=True)
        db.add(admin)
        db.flush()
        audit(db, "user.create", "user", admin.id, detail={"name": admin.name, "role": "admin"})
    now = utcnow()
    stale = db.scalars(
        select(ApiToken).where(
            ApiToken.user_id == admin.id, ApiToken.kind == "login", ApiToken.revoked_at.is_(None)
        )
    ).all()
    for tok in stale:
        tok.revoked_at = now
    secret, tok = issue_token(
        db, admin, kind="login", name="first login", expires_at=now + LOGIN_TOKEN_TTL, one_time=True
    )
    audit(db, "token.issue", "token", tok.id, detail={"user": admin.name, "kind": "login"})
    db.commit()
    return secret
