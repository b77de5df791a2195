"""Devices and phantoms: listing, registering, changing and deleting, each change audited.

A device or phantom that sessions refer to is never deleted: its sessions' records would
lose what they were measured on. :func:`delete_device` / :func:`delete_phantom` refuse it
with a :class:`~app.storage.repository.ConflictError` (409) that says to deactivate it
instead (``active = false``: it leaves the run form and the overview, and its history
stays). The check is a query, and the database's ``ON DELETE RESTRICT`` backs it up when
a session is created at the same moment.

Like the repository, every function takes a Session, flushes and never commits.
"""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import func, select
from sqlalchemy import update as sql_update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.storage import repository as repo
from app.storage.audit import audit
from app.storage.models import Device, Phantom, ProfileVersion, ProtocolVersion, QASession
from app.storage.repository.base import where_given

M = TypeVar("M", Device, Phantom)


def _flush(s: Session, what: str) -> None:
    """Flush; a unique or reference violation becomes a ConflictError naming ``what``."""
    try:
        s.flush()
    except IntegrityError as exc:
        s.rollback()
        text = str(exc.orig).lower()
        if "unique" in text or "duplicate" in text:
            raise repo.ConflictError(f"{what}: that name is taken") from None
        if "foreign key" in text or "restrict" in text:
            raise repo.InUseError(
                f"{what} is used by sessions; deactivate it instead of deleting it"
            ) from None
        raise repo.ConflictError(f"{what} conflicts with existing data") from None


def list_devices(
    s: Session,
    *,
    room: str | None = None,
    kind: str | None = None,
    active: bool | None = None,
    limit: int = 100,
    offset: int = 0,
) -> repo.Page:
    q = where_given(
        select(Device), (Device.room, room), (Device.kind, kind), (Device.active, active)
    )
    return repo.page(s, q, Device.name, limit, offset, tiebreak=Device.id)


def list_phantoms(
    s: Session, *, active: bool | None = None, limit: int = 100, offset: int = 0
) -> repo.Page:
    q = where_given(select(Phantom), (Phantom.active, active))
    return repo.page(s, q, Phantom.name, limit, offset, tiebreak=Phantom.id)


def _entity(row: Device | Phantom) -> str:
    return "device" if isinstance(row, Device) else "phantom"


def create(s: Session, model: type[M], fields: dict[str, Any], *, user_id: int | None) -> M:
    """Register a device or phantom from validated ``fields``."""
    row = model(**fields)
    s.add(row)
    entity = _entity(row)
    _flush(s, f"{entity} {fields.get('name')!r}")
    audit(s, f"{entity}.create", entity, row.id, user_id=user_id, detail={"name": row.name})
    return row


def update(s: Session, row: M, changes: dict[str, Any], *, user_id: int | None) -> M:
    """Apply ``changes`` (the fields a PATCH set); the audit event names the fields and
    their old and new values (values are short catalogue fields)."""
    entity = _entity(row)
    diff = {k: [getattr(row, k), v] for k, v in changes.items() if getattr(row, k) != v}
    for key, value in changes.items():
        setattr(row, key, value)
    _flush(s, f"{entity} {row.name!r}")
    if diff:
        audit(s, f"{entity}.update", entity, row.id, user_id=user_id, detail={"changes": diff})
    return row


def check_device_defaults(s: Session, values: dict[str, Any]) -> None:
    """The run-form defaults must name a phantom, protocol and profile that exist
    (InvalidError, a 422)."""
    pid = values.get("default_phantom_id")
    if pid is not None and s.get(Phantom, pid) is None:
        raise repo.InvalidError(f"default_phantom_id: phantom {pid} does not exist")
    for key, model, what in (("default_protocol_name", ProtocolVersion, "protocol"),
                             ("default_profile_name", ProfileVersion, "profile")):  # fmt: skip
        name = values.get(key)
        if name is not None and s.scalar(select(model.id).where(model.name == name)) is None:
            raise repo.InvalidError(f"{key}: unknown {what} {name!r}")


def sessions_using(s: Session, row: Device | Phantom) -> int:
    col = QASession.device_id if isinstance(row, Device) else QASession.phantom_id
    return int(s.scalar(select(func.count()).select_from(QASession).where(col == row.id)) or 0)


def delete(s: Session, row: Device | Phantom, *, user_id: int | None) -> None:
    """Delete a device or phantom that no session refers to; else ConflictError (409)."""
    entity = _entity(row)
    n = sessions_using(s, row)
    if n:
        raise repo.InUseError(
            f"{entity} {row.name!r} is used by {n} session{'s' if n != 1 else ''}; its records "
            "must keep it, so deactivate it instead of deleting it"
        )
    ident, name = row.id, row.name
    if isinstance(row, Phantom):
        # No foreign key holds a device's default phantom (migration 0007): clear it here.
        s.execute(
            sql_update(Device)
            .where(Device.default_phantom_id == ident)
            .values(default_phantom_id=None)
        )
    s.delete(row)
    _flush(s, f"{entity} {name!r}")
    audit(s, f"{entity}.delete", entity, ident, user_id=user_id, detail={"name": name})


# --------------------------------------------------------------------------- protocols, profiles

Versioned = ProtocolVersion | ProfileVersion


def versions(s: Session, model: type[Versioned], name: str) -> list[Any]:
    """Every stored version of one protocol or profile, oldest first."""
    return list(s.scalars(select(model).where(model.name == name).order_by(model.version)))


def add_version(
    s: Session,
    model: type[Versioned],
    definition: dict[str, Any],
    *,
    user_id: int | None,
) -> Any:
    """Validate and store ``definition`` as the next version (``InvalidError`` names the
    problem); a concurrent store of the same version is a ConflictError."""
    what = "protocol" if model is ProtocolVersion else "profile"
    add = repo.add_protocol_version if model is ProtocolVersion else repo.add_profile_version
    try:
        row = add(s, definition, user_id=user_id)
    except IntegrityError:
        s.rollback()
        raise repo.ConflictError(
            f"{what} {definition.get('name')!r}: another version was stored at the same "
            "moment; try again"
        ) from None
    except repo.InvalidError as exc:
        raise repo.InvalidError(f"invalid {what}: {exc}") from None
    audit(s, f"{what}.create", what, f"{row.name}@{row.version}", user_id=user_id)
    return row
