"""``/api/v1/protocols`` and ``/api/v1/profiles``: versioned QA protocols and tolerance profiles.

The built-ins (``app.core.protocols.BUILTIN_PROTOCOLS``, ``app.core.tolerances
.BUILTIN_PROFILES``) are always listed; physicists add new ones and new versions of any
(including a built-in's name), which are stored in the database. A version, once stored,
is never changed: a session and its results record the name and version they used.
Definitions are validated by the core's ``from_dict`` and stored as its ``to_dict``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Body
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.api.deps import DbSession, Physicist, Viewer, audit
from app.api.errors import ApiError
from app.api.routes._crud import commit_or_409
from app.api.schemas import VersionedOut, _finite_json
from app.storage.models import ProfileVersion, ProtocolVersion, User

router = APIRouter(tags=["protocols and profiles"])


def _builtin_protocols() -> dict[str, Any]:
    from app.core.protocols import BUILTIN_PROTOCOLS

    return dict(BUILTIN_PROTOCOLS)


def _builtin_profiles() -> dict[str, Any]:
    from app.core.tolerances import BUILTIN_PROFILES

    return dict(BUILTIN_PROFILES)


def _protocol_from_dict(data: dict[str, Any]) -> Any:
    from app.core.protocols import Protocol

    return Protocol.from_dict(data)


def _profile_from_dict(data: dict[str, Any]) -> Any:
    from app.core.tolerances import ToleranceProfile

    return ToleranceProfile.from_dict(data)


@dataclass(frozen=True)
class Kind:
    """One versioned catalogue: protocols or tolerance profiles."""

    what: str
    model: type[ProtocolVersion] | type[ProfileVersion]
    builtins: Callable[[], dict[str, Any]]
    parse: Callable[[dict[str, Any]], Any]

    def builtin_entries(self) -> list[VersionedOut]:
        return [
            VersionedOut(name=n, version=int(o.version), builtin=True, definition=o.to_dict())
            for n, o in self.builtins().items()
        ]

    def entries(self, db: Session, name: str | None = None) -> list[VersionedOut]:
        """Every version, built-ins first; a stored row shadows a built-in of equal version."""
        q = select(self.model).order_by(self.model.name, self.model.version)
        if name is not None:
            q = q.where(self.model.name == name)
        stored = [
            VersionedOut(
                name=r.name,
                version=r.version,
                builtin=bool(r.builtin),
                definition=r.definition,
                created_at=r.created_at,
            )
            for r in db.scalars(q)
        ]
        seen = {(e.name, e.version) for e in stored}
        builtins = [
            e
            for e in self.builtin_entries()
            if (name is None or e.name == name) and (e.name, e.version) not in seen
        ]
        return sorted(builtins + stored, key=lambda e: (e.name, e.version))

    def latest(self, db: Session) -> list[VersionedOut]:
        by_name: dict[str, VersionedOut] = {}
        for e in self.entries(db):
            by_name[e.name] = e  # sorted by version, so the last one wins
        return list(by_name.values())

    def get(self, db: Session, name: str, version: int | None = None) -> VersionedOut:
        versions = self.entries(db, name)
        if not versions:
            raise ApiError(404, f"unknown {self.what} {name!r}", "not_found")
        if version is None:
            return versions[-1]
        for e in versions:
            if e.version == version:
                return e
        raise ApiError(404, f"{self.what} {name!r} has no version {version}", "not_found")

    def resolve(self, db: Session, name: str, version: int | None = None) -> Any:
        """The core object (``Protocol`` / ``ToleranceProfile``) of a stored version."""
        entry = self.get(db, name, version)
        data = dict(entry.definition)
        data.setdefault("name", entry.name)
        data["version"] = entry.version
        if entry.builtin and (entry.name, entry.version) in {
            (n, int(o.version)) for n, o in self.builtins().items()
        }:
            return self.builtins()[entry.name]
        return self.parse(data)

    def validate(self, data: dict[str, Any], name: str, version: int) -> Any:
        data = {**data, "name": name, "version": version}
        data.pop("builtin", None)
        try:
            return self.parse(data)
        except (ValueError, TypeError, KeyError) as exc:
            raise ApiError(422, f"invalid {self.what}: {exc}", "validation_error") from None

    def next_version(self, db: Session, name: str) -> int:
        stored = db.scalar(select(func.max(self.model.version)).where(self.model.name == name))
        builtin = self.builtins().get(name)
        return max(int(stored or 0), int(builtin.version) if builtin is not None else 0) + 1

    def store(self, db: Session, user: User, obj: Any) -> VersionedOut:
        row = self.model(
            name=obj.name,
            version=int(obj.version),
            definition=obj.to_dict(),
            builtin=False,
            created_by_id=user.id,
        )
        db.add(row)
        audit(db, user, f"{self.what}.create", self.what, f"{obj.name}@{obj.version}")
        commit_or_409(db, f"{self.what} {obj.name!r} version {obj.version}")
        return VersionedOut(
            name=row.name,
            version=row.version,
            builtin=False,
            definition=row.definition,
            created_at=row.created_at,
        )


PROTOCOLS = Kind("protocol", ProtocolVersion, _builtin_protocols, _protocol_from_dict)
PROFILES = Kind("profile", ProfileVersion, _builtin_profiles, _profile_from_dict)


def _definition(body: dict[str, Any]) -> dict[str, Any]:
    try:
        return _finite_json(body)
    except ValueError as exc:
        raise ApiError(422, f"invalid definition: {exc}", "validation_error") from None


def _name_of(body: dict[str, Any], what: str) -> str:
    name = body.get("name")
    if not isinstance(name, str) or not name.strip() or len(name) > 100:
        raise ApiError(422, f"{what} 'name' must be a string of 1 to 100 characters")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise ApiError(422, f"{what} 'name' must not contain control characters")
    return name.strip()


def _routes(kind: Kind, plural: str) -> None:
    @router.get(f"/{plural}", response_model=list[VersionedOut], name=f"list_{plural}")
    def list_latest(db: DbSession, _: Viewer) -> list[VersionedOut]:
        """The newest version of each."""
        return kind.latest(db)

    @router.get(f"/{plural}/{{name}}", response_model=VersionedOut, name=f"get_{kind.what}")
    def get_latest(name: str, db: DbSession, _: Viewer) -> VersionedOut:
        return kind.get(db, name)

    @router.get(
        f"/{plural}/{{name}}/versions",
        response_model=list[VersionedOut],
        name=f"list_{kind.what}_versions",
    )
    def list_versions(name: str, db: DbSession, _: Viewer) -> list[VersionedOut]:
        versions = kind.entries(db, name)
        if not versions:
            raise ApiError(404, f"unknown {kind.what} {name!r}", "not_found")
        return versions

    @router.get(
        f"/{plural}/{{name}}/versions/{{version}}",
        response_model=VersionedOut,
        name=f"get_{kind.what}_version",
    )
    def get_version(name: str, version: int, db: DbSession, _: Viewer) -> VersionedOut:
        return kind.get(db, name, version)

    @router.post(
        f"/{plural}", response_model=VersionedOut, status_code=201, name=f"create_{kind.what}"
    )
    def create(
        db: DbSession, user: Physicist, body: Annotated[dict[str, Any], Body()]
    ) -> VersionedOut:
        """A new one, as version 1; the body is the core's ``to_dict`` form."""
        body = _definition(body)
        name = _name_of(body, kind.what)
        if kind.entries(db, name):
            raise ApiError(
                409,
                f"{kind.what} {name!r} exists; POST /{plural}/{name}/versions for a new version",
                "conflict",
            )
        return kind.store(db, user, kind.validate(body, name, 1))

    @router.post(
        f"/{plural}/{{name}}/versions",
        response_model=VersionedOut,
        status_code=201,
        name=f"new_{kind.what}_version",
    )
    def new_version(
        name: str, db: DbSession, user: Physicist, body: Annotated[dict[str, Any], Body()]
    ) -> VersionedOut:
        """A new version of an existing one (built-in or stored)."""
        body = _definition(body)
        if not kind.entries(db, name):
            raise ApiError(404, f"unknown {kind.what} {name!r}", "not_found")
        if "name" in body and body["name"] != name:
            raise ApiError(422, f"the body names {body['name']!r} but the URL {name!r}")
        return kind.store(db, user, kind.validate(body, name, kind.next_version(db, name)))


_routes(PROTOCOLS, "protocols")
_routes(PROFILES, "profiles")
