"""Protocols and tolerance profiles: built-ins, versions, resolution by name."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.protocols import BUILTIN_PROTOCOLS, Protocol, ProtocolError
from app.storage.models import (
    ProfileVersion,
    ProtocolVersion,
)
from app.storage.repository.base import InvalidError, NotFoundError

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
