"""``/api/v1/protocols`` and ``/api/v1/profiles``: versioned QA protocols and tolerance profiles.

The built-ins are registered in the database at start-up (``repository.ensure_builtins``);
physicists add new ones and new versions of any, built-in names included. A stored
version never changes: sessions and results record the name and version they used.
Definitions are validated by the core's ``from_dict`` and stored as its ``to_dict``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query
from pydantic import BaseModel
from sqlalchemy.orm import Session

from app.api.deps import DbSession, Physicist, Viewer
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.schemas import NAME_PATTERN, Id, NameParam, Version, VersionedOut, _finite_json
from app.api.validation import check_protocol_reach
from app.storage import repository as repo
from app.storage.models import Phantom, ProfileVersion, ProtocolVersion

router = APIRouter(tags=["protocols and profiles"])
#: A protocol of a thousand poses is about 100 kB.
MAX_DEFINITION_BYTES = 1024 * 1024
DefinitionBody = Annotated[
    dict[str, Any],
    Body(
        description="the core object's to_dict() form",
        json_schema_extra={
            "required": ["name"],
            "properties": {
                "name": {
                    "type": "string",
                    "minLength": 1,
                    "maxLength": 100,
                    "pattern": NAME_PATTERN,
                }
            },
        },
    ),
]


@dataclass(frozen=True)
class Kind:
    what: str
    model: type[ProtocolVersion] | type[ProfileVersion]

    def rows(self, db: Session, name: str) -> list[Any]:
        return repo.version_history(db, self.model, name)

    def get(self, db: Session, name: str, version: int | None = None) -> Any:
        rows = self.rows(db, name)
        if not rows:
            raise ApiError(404, f"unknown {self.what} {name!r}", "not_found")
        if version is None:
            return rows[-1]
        for r in rows:
            if r.version == version:
                return r
        raise ApiError(404, f"{self.what} {name!r} has no version {version}", "not_found")

    def store(self, db: Session, user: Any, body: dict[str, Any], phantom_id: int | None) -> Any:
        if self.model is ProtocolVersion:
            # Poses the phantom cannot reach are refused now, not at the first run.
            ph = repo.get(db, Phantom, phantom_id) if phantom_id is not None else None
            check_protocol_reach(
                body, ph.geometry if ph else None, ph.name if ph else "default hexapod"
            )
        elif phantom_id is not None:
            raise ApiError(422, "phantom_id applies to protocols only", "validation_error")
        row = repo.store_version(db, self.model, body, user_id=user.id)
        db.commit()
        return row


PROTOCOLS = Kind("protocol", ProtocolVersion)
PROFILES = Kind("profile", ProfileVersion)
#: ``?phantom_id=``: check a protocol's poses against that phantom's strut stroke (without
#: it, against the default hexapod geometry that phantoms without a geometry use).
PhantomIdParam = Annotated[Id | None, Query(description="protocols: check reach on this phantom")]


def _definition(body: Any) -> dict[str, Any]:
    if not isinstance(body, dict):
        raise ApiError(422, "the body must be a JSON object", "validation_error")
    try:
        _finite_json(body)
    except ValueError as exc:
        raise ApiError(422, f"invalid definition: {exc}", "validation_error") from None
    if len(json.dumps(body)) > MAX_DEFINITION_BYTES:
        raise ApiError(
            422, f"the definition is larger than {MAX_DEFINITION_BYTES} bytes", "validation_error"
        )
    name = body.get("name")
    if not isinstance(name, str) or not name.strip() or len(name) > 100:
        raise ApiError(422, "'name' must be a string of 1 to 100 characters", "validation_error")
    return {k: v for k, v in body.items() if k not in ("version", "builtin")}


def _routes(kind: Kind, plural: str) -> None:
    @router.get(f"/{plural}", response_model=list[VersionedOut], name=f"list_{plural}")
    def list_latest(db: DbSession, _: Viewer) -> list[Any]:
        """The newest version of each."""
        return repo.list_versions(db, kind.model, latest_only=True)

    @router.get(f"/{plural}/{{name}}", response_model=VersionedOut, name=f"get_{kind.what}")
    def get_latest(name: NameParam, db: DbSession, _: Viewer) -> Any:
        return kind.get(db, name)

    @router.get(
        f"/{plural}/{{name}}/versions",
        response_model=list[VersionedOut],
        name=f"list_{kind.what}_versions",
    )
    def list_versions(name: NameParam, db: DbSession, _: Viewer) -> list[Any]:
        kind.get(db, name)
        return kind.rows(db, name)

    @router.get(
        f"/{plural}/{{name}}/versions/{{version}}",
        response_model=VersionedOut,
        name=f"get_{kind.what}_version",
    )
    def get_version(name: NameParam, version: Version, db: DbSession, _: Viewer) -> Any:
        return kind.get(db, name, version)

    @router.post(
        f"/{plural}",
        response_model=VersionedOut,
        status_code=201,
        name=f"create_{kind.what}",
        responses=errors(409, s404="No phantom with that phantom_id"),
    )
    def create(
        db: DbSession, user: Physicist, body: DefinitionBody, phantom_id: PhantomIdParam = None
    ) -> Any:
        """A new one, stored as version 1 (409 if the name exists). A protocol whose poses
        the phantom cannot reach is refused with 422 ``out_of_reach``, naming the pose."""
        body = _definition(body)
        if kind.rows(db, body["name"].strip()):
            raise ApiError(
                409,
                f"{kind.what} {body['name']!r} exists; POST /api/v1/{plural}/NAME/versions "
                "to add a version",
                "conflict",
            )
        return kind.store(db, user, body, phantom_id)

    @router.post(
        f"/{plural}/{{name}}/versions",
        response_model=VersionedOut,
        status_code=201,
        name=f"new_{kind.what}_version",
        responses=errors(409, s404="No such name, or no phantom with that phantom_id"),
    )
    def new_version(
        name: NameParam,
        db: DbSession,
        user: Physicist,
        body: DefinitionBody,
        phantom_id: PhantomIdParam = None,
    ) -> Any:
        """The next version of an existing one (built-in or stored)."""
        body = _definition({"name": name, **body})
        if body["name"] != name:
            raise ApiError(422, f"the body names {body['name']!r} but the URL {name!r}")
        kind.get(db, name)
        return kind.store(db, user, body, phantom_id)


_routes(PROTOCOLS, "protocols")
_routes(PROFILES, "profiles")


# ------------------------------------------------------------------------ prediction


class PredictedPoseOut(BaseModel):
    pose_id: str
    n_frames: float
    u_calibration: dict[str, float]
    u_error: dict[str, float]


class PredictedEvaluationOut(BaseModel):
    poses: list[PredictedPoseOut]
    max_u_error: dict[str, float]


class ProtocolPredictionOut(BaseModel):
    """``app.core.design.ProtocolPrediction.to_dict()``: 1σ uncertainties (mm, degrees)."""

    protocol: dict[str, Any]
    tracker: dict[str, Any]
    profile: str
    n_setups: int
    phantom_error: dict[str, float]
    calibration: dict[str, float]
    calibration_axes: dict[str, list[float]]
    evaluation: PredictedEvaluationOut
    time_s: dict[str, float]


@lru_cache(maxsize=64)
def _predict(protocol_json: str, tracker: str, profile_json: str) -> dict[str, Any]:
    """The prediction of a stored (immutable) protocol version; cached, as it costs ~0.5 s."""
    from app.core.design import predict_protocol
    from app.core.protocols import Protocol
    from app.core.tolerances import ToleranceProfile

    protocol = Protocol.from_dict(json.loads(protocol_json))
    profile = ToleranceProfile.from_dict(json.loads(profile_json))
    return predict_protocol(protocol, tracker, profile).to_dict()


@router.get(
    "/protocols/{name}/predict",
    response_model=ProtocolPredictionOut,
    name="predict_protocol",
)
def predict(
    name: NameParam,
    db: DbSession,
    _: Viewer,
    tracker: Annotated[str, Query(max_length=100)] = "polaris-like",
    profile: Annotated[str, Query(max_length=100)] = "srs",
    version: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
) -> Any:
    """What the protocol will measure with a tracker preset before it runs: the Cramér–Rao
    bound of its calibration, that uncertainty at every evaluation pose, and the session
    time (docs/method.md)."""
    from app.core.simulator import TRACKER_PRESETS

    if tracker not in TRACKER_PRESETS:
        raise ApiError(
            422,
            f"unknown tracker preset {tracker!r}; built in: {', '.join(TRACKER_PRESETS)}",
            "validation_error",
        )
    proto = repo.resolve_protocol(db, name, version)
    prof = repo.resolve_profile(db, profile)
    return _predict(
        json.dumps(proto.to_dict(), sort_keys=True), tracker, json.dumps(prof.to_dict())
    )
