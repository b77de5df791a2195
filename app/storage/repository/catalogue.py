"""The catalogue: devices, phantoms, protocols and tolerance profiles.

Protocols and profiles are versioned: a stored version is never changed, a new definition
is the next version, and the built-ins are registered by :func:`ensure_builtins`.

Devices and phantoms are listed, registered, changed and deleted, each change audited. A
device or phantom that sessions refer to is never deleted: its sessions' records would
lose what they were measured on. :func:`delete_item` refuses it with an
:class:`~app.storage.repository.base.InUseError` (409) that says to deactivate it instead
(``active = false``: it leaves the run form and the overview, and its history stays). The
check is a query, and the database's ``ON DELETE RESTRICT`` backs it up when a session is
created at the same moment.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import func, select
from sqlalchemy import update as sql_update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.protocols import BUILTIN_PROTOCOLS, Protocol, ProtocolError
from app.storage.audit import audit
from app.storage.models import Device, Phantom, ProfileVersion, ProtocolVersion, QASession
from app.storage.repository.base import (
    ConflictError,
    InUseError,
    InvalidError,
    NotFoundError,
    Page,
    page,
    where_given,
)

if TYPE_CHECKING:
    from app.core.tolerances import ToleranceProfile

V = TypeVar("V", ProtocolVersion, ProfileVersion)


def _builtin_profiles() -> dict[str, ToleranceProfile]:
    from app.core.tolerances import BUILTIN_PROFILES

    return dict(BUILTIN_PROFILES)


def ensure_builtins(s: Session) -> None:
    """Register the built-in protocols and tolerance profiles, if not there yet."""
    have_p = {tuple(r) for r in s.execute(select(ProtocolVersion.name, ProtocolVersion.version))}
    for p in BUILTIN_PROTOCOLS.values():
        if (p.name, p.version) not in have_p:
            s.add(
                ProtocolVersion(
                    name=p.name, version=p.version, definition=p.to_dict(), builtin=True
                )
            )
    from app.core.tolerances import BUILTIN_PROFILE_VERSIONS

    have_t = {tuple(r) for r in s.execute(select(ProfileVersion.name, ProfileVersion.version))}
    for t in BUILTIN_PROFILE_VERSIONS:
        if (t.name, t.version) not in have_t:
            s.add(
                ProfileVersion(name=t.name, version=t.version, definition=t.to_dict(), builtin=True)
            )
    s.flush()


def _latest(
    s: Session, model: type[ProtocolVersion] | type[ProfileVersion], name: str, version: int | None
) -> Any:
    q = select(model).where(model.name == name)
    q = (
        q.where(model.version == version)
        if version is not None
        else q.order_by(model.version.desc())
    )
    return s.scalars(q.limit(1)).first()


def _next_version(
    s: Session, model: type[ProtocolVersion] | type[ProfileVersion], name: str
) -> int:
    return (s.scalar(select(func.max(model.version)).where(model.name == name)) or 0) + 1


def _add_version(
    s: Session,
    model: type[V],
    name: str,
    version: int,
    definition: dict[str, Any],
    user_id: int | None,
) -> V:
    """Store a user-made (not built-in) version row."""
    row = model(
        name=name, version=version, definition=definition, builtin=False, created_by_id=user_id
    )
    s.add(row)
    s.flush()
    return row


def resolve_protocol(s: Session, name: str, version: int | None = None) -> Protocol:
    """A stored protocol version (the newest when ``version`` is None), else a built-in."""
    row = _latest(s, ProtocolVersion, name, version)
    if row is not None:
        p = Protocol.from_dict({**row.definition, "version": row.version})
        return replace(p, builtin=row.builtin)
    builtin = BUILTIN_PROTOCOLS.get(name)
    if builtin is not None and version in (None, builtin.version):
        return builtin
    what = f"protocol {name!r}" + (f" version {version}" if version is not None else "")
    raise NotFoundError(f"{what} does not exist")


def resolve_profile(s: Session, name: str, version: int | None = None) -> ToleranceProfile:
    """A stored tolerance profile version (the newest when ``version`` is None), else a built-in."""
    from app.core.tolerances import ToleranceProfile

    row = _latest(s, ProfileVersion, name, version)
    if row is not None:
        return ToleranceProfile.from_dict({**row.definition, "version": row.version})
    from app.core.tolerances import BUILTIN_PROFILE_VERSIONS

    builtin = _builtin_profiles().get(name)
    if builtin is not None and version in (None, builtin.version):
        return builtin
    for old in BUILTIN_PROFILE_VERSIONS:
        if old.name == name and old.version == version:
            return old
    what = f"tolerance profile {name!r}" + (f" version {version}" if version is not None else "")
    raise NotFoundError(f"{what} does not exist")


def add_protocol_version(
    s: Session, definition: dict[str, Any], *, user_id: int | None = None
) -> ProtocolVersion:
    """Store ``definition`` as the next version of its protocol (validated first)."""
    try:
        p = Protocol.from_dict({**definition, "version": 1})
    except ProtocolError as exc:
        raise InvalidError(str(exc)) from None
    version = _next_version(s, ProtocolVersion, p.name)
    definition = {**p.to_dict(), "version": version, "builtin": False}
    return _add_version(s, ProtocolVersion, p.name, version, definition, user_id)


def add_profile_version(
    s: Session, definition: dict[str, Any], *, user_id: int | None = None
) -> ProfileVersion:
    """Store ``definition`` as the next version of its tolerance profile (validated first)."""
    from app.core.tolerances import ToleranceProfile

    name = definition.get("name") if isinstance(definition, dict) else None
    if not isinstance(name, str) or not name.strip():
        raise InvalidError("profile 'name' must be a non-empty string")
    version = _next_version(s, ProfileVersion, name)
    try:
        prof = ToleranceProfile.from_dict({**definition, "version": version})
    except (ValueError, TypeError, KeyError) as exc:
        raise InvalidError(f"invalid tolerance profile: {exc}") from None
    return _add_version(s, ProfileVersion, prof.name, version, prof.to_dict(), user_id)


def list_versions(
    s: Session, model: type[ProtocolVersion] | type[ProfileVersion], *, latest_only: bool = False
) -> list[Any]:
    rows: list[Any] = list(s.scalars(select(model).order_by(model.name, model.version)))
    if not latest_only:
        return rows
    newest: dict[str, Any] = {}
    for r in rows:
        newest[r.name] = r  # a ProtocolVersion or ProfileVersion
    return list(newest.values())


# --------------------------------------------------------------------------- devices, phantoms

M = TypeVar("M", Device, Phantom)


def _flush(s: Session, what: str) -> None:
    """Flush; a unique or reference violation becomes a ConflictError naming ``what``."""
    try:
        s.flush()
    except IntegrityError as exc:
        s.rollback()
        text = str(exc.orig).lower()
        if "unique" in text or "duplicate" in text:
            raise ConflictError(f"{what}: that name is taken") from None
        if "foreign key" in text or "restrict" in text:
            raise InUseError(
                f"{what} is used by sessions; deactivate it instead of deleting it"
            ) from None
        raise ConflictError(f"{what} conflicts with existing data") from None


def list_devices(
    s: Session,
    *,
    room: str | None = None,
    kind: str | None = None,
    active: bool | None = None,
    limit: int = 100,
    offset: int = 0,
) -> Page:
    q = where_given(
        select(Device), (Device.room, room), (Device.kind, kind), (Device.active, active)
    )
    return page(s, q, Device.name, limit, offset, tiebreak=Device.id)


def list_phantoms(
    s: Session, *, active: bool | None = None, limit: int = 100, offset: int = 0
) -> Page:
    q = where_given(select(Phantom), (Phantom.active, active))
    return page(s, q, Phantom.name, limit, offset, tiebreak=Phantom.id)


def _entity(row: Device | Phantom) -> str:
    return "device" if isinstance(row, Device) else "phantom"


def create_item(s: Session, model: type[M], fields: dict[str, Any], *, user_id: int | None) -> M:
    """Register a device or phantom from validated ``fields``."""
    row = model(**fields)
    s.add(row)
    entity = _entity(row)
    _flush(s, f"{entity} {fields.get('name')!r}")
    audit(s, f"{entity}.create", entity, row.id, user_id=user_id, detail={"name": row.name})
    return row


def update_item(s: Session, row: M, changes: dict[str, Any], *, user_id: int | None) -> M:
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
        raise InvalidError(f"default_phantom_id: phantom {pid} does not exist")
    for key, model, what in (("default_protocol_name", ProtocolVersion, "protocol"),
                             ("default_profile_name", ProfileVersion, "profile")):  # fmt: skip
        name = values.get(key)
        if name is not None and s.scalar(select(model.id).where(model.name == name)) is None:
            raise InvalidError(f"{key}: unknown {what} {name!r}")


def sessions_using(s: Session, row: Device | Phantom) -> int:
    col = QASession.device_id if isinstance(row, Device) else QASession.phantom_id
    return int(s.scalar(select(func.count()).select_from(QASession).where(col == row.id)) or 0)


def delete_item(s: Session, row: Device | Phantom, *, user_id: int | None) -> None:
    """Delete a device or phantom that no session refers to; else ConflictError (409)."""
    entity = _entity(row)
    n = sessions_using(s, row)
    if n:
        raise InUseError(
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


# --------------------------------------------------------------------------- audited versions

Versioned = ProtocolVersion | ProfileVersion


def version_history(s: Session, model: type[Versioned], name: str) -> list[Any]:
    """Every stored version of one protocol or profile, oldest first."""
    return list(s.scalars(select(model).where(model.name == name).order_by(model.version)))


def store_version(
    s: Session,
    model: type[Versioned],
    definition: dict[str, Any],
    *,
    user_id: int | None,
) -> Any:
    """Validate and store ``definition`` as the next version (``InvalidError`` names the
    problem); a concurrent store of the same version is a ConflictError."""
    what = "protocol" if model is ProtocolVersion else "profile"
    add = add_protocol_version if model is ProtocolVersion else add_profile_version
    try:
        row = add(s, definition, user_id=user_id)
    except IntegrityError:
        s.rollback()
        raise ConflictError(
            f"{what} {definition.get('name')!r}: another version was stored at the same "
            "moment; try again"
        ) from None
    except InvalidError as exc:
        raise InvalidError(f"invalid {what}: {exc}") from None
    audit(s, f"{what}.create", what, f"{row.name}@{row.version}", user_id=user_id)
    return row
