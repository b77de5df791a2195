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
from app.storage.models import ApiToken, AuditEvent, Phantom, User, utcnow
from app.storage.vocab import Attachment, Role, TokenKind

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
    phantom_id: int | None = None,
) -> tuple[str, ApiToken]:
    """Create a token for ``user``; returns the secret (shown once) and the stored row.

    With ``phantom_id`` it is a room agent's token, good only for that phantom's agent
    endpoints (:func:`app.api.deps.get_agent_token`).
    """
    secret = new_token_secret()
    tok = ApiToken(
        user_id=user.id,
        token_hash=hash_token(secret),
        prefix=secret[:12],
        kind=kind,
        name=name,
        expires_at=expires_at,
        one_time=one_time,
        phantom_id=phantom_id,
    )
    db.add(tok)
    db.flush()
    return secret, tok


def agent_user_name(phantom: Phantom) -> str:
    return f"agent:{phantom.name}"[:100]


def issue_agent_token(db: Session, phantom: Phantom, name: str = "agent") -> tuple[str, ApiToken]:
    """A token for the room agent of ``phantom``, under a user of its own (created on
    first use) so that the audit log names the agent. Marks the phantom agent-attached.
    Does not commit."""
    uname = agent_user_name(phantom)
    user = db.scalars(select(User).where(User.name == uname)).first()
    if user is None:
        user = User(name=uname, role=Role.VIEWER, active=True)
        db.add(user)
        db.flush()
        audit(
            db, "user.create", "user", user.id,
            detail={"name": uname, "role": Role.VIEWER, "agent": True},
        )  # fmt: skip
    if phantom.attachment != Attachment.AGENT:
        phantom.attachment = Attachment.AGENT
        audit(db, "phantom.attach", "phantom", phantom.id, detail={"attachment": Attachment.AGENT})
    secret, tok = issue_token(db, user, kind="api", name=name, phantom_id=phantom.id)
    audit(
        db, "token.issue", "token", tok.id,
        detail={"user": uname, "kind": "agent", "phantom": phantom.id},
    )  # fmt: skip
    return secret, tok


def admin_has_logged_in(db: Session) -> bool:
    q = (
        select(AuditEvent.id)
        .join(User, User.id == AuditEvent.user_id)
        .where(AuditEvent.action == "auth.login", User.role == Role.ADMIN)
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
        admin = User(name=BOOTSTRAP_ADMIN, role=Role.ADMIN, active=True)
        db.add(admin)
        db.flush()
        audit(db, "user.create", "user", admin.id, detail={"name": admin.name, "role": Role.ADMIN})
    now = utcnow()
    stale = db.scalars(
        select(ApiToken).where(
            ApiToken.user_id == admin.id,
            ApiToken.kind == TokenKind.LOGIN,
            ApiToken.revoked_at.is_(None),
        )
    ).all()
    for tok in stale:
        tok.revoked_at = now
    secret, tok = issue_token(
        db,
        admin,
        kind=TokenKind.LOGIN,
        name="first login",
        expires_at=now + LOGIN_TOKEN_TTL,
        one_time=True,
    )
    audit(db, "token.issue", "token", tok.id, detail={"user": admin.name, "kind": TokenKind.LOGIN})
    db.commit()
    return secret
