"""``POST /api/v1/devices/{id}/imports``: a recorded session, analysed as the CLI would.

Multipart form: ``poses`` (the project's ``poses.csv``) and ``frames`` (a file in
``format``: ``trackqa`` = the project's ``frames.csv``, ``plus`` = PLUS ``.igs.mha``,
``alignrt`` = AlignRT real-time deltas, ``csv`` = generic CSV with ``columns``, ``ndi`` =
an NDI Track or sample-application export), plus the optional fields ``transform`` (PLUS;
an NDI export's port handle), ``mapping`` (axis mapping; defaults to the device's),
``columns``, ``profile``, ``profile_version``, ``method``, ``protocol`` and
``conditions`` (a JSON object).

The raw data is stored as received and analysed; the answer is ``201`` with the completed
session. An ``Idempotency-Key`` header makes the import safe to retry: a second request
with the same key for the same device, the same files and the same options answers ``200``
with the first session and stores nothing new. The key covers the whole request, as
payment APIs do: a request that reuses a key with other files or any other option (format,
transform, mapping, columns, profile, method, protocol, conditions, time offset) is refused
with ``409 idempotency_mismatch``. The request's fingerprint (SHA-256 of the files and the
canonical JSON of the options) is kept in the session's ``analysis_options`` as
``request_sha256``; a session stored before fingerprints existed answers every retry.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from functools import partial
from typing import Annotated, Any, BinaryIO

from fastapi import APIRouter, File, Form, Header, Request, UploadFile
from fastapi.responses import JSONResponse

from app.api.deps import DbSession, Operator
from app.api.errors import ApiError, error_response, not_found
from app.api.openapi import ErrorOut, errors
from app.api.routes.sessions import session_out
from app.api.schemas import FreeObject, Id, Method, SessionOut, Version
from app.core.text import check_text
from app.importers.push import json_nesting_depth
from app.storage import repository as repo
from app.storage.models import Device, QASession
from app.storage.vocab import SessionStatus

router = APIRouter(tags=["imports"])
FORMATS = ("trackqa", "plus", "alignrt", "csv", "ndi")
MAX_KEY_LENGTH = 200
#: A protocol has at most a few thousand poses; a bigger poses.csv is not one.
MAX_POSES_BYTES = 4 * 1024 * 1024
MAX_CONDITIONS_CHARS = 16_384
#: One more than the schemas' free-object depth: the object itself is a level.
MAX_CONDITIONS_DEPTH = 8
#: A clock offset between poses and frames larger than a day is not an offset.
MAX_TIME_OFFSET_S = 86_400.0


def _text_field(value: str | None, what: str, max_length: int = 300) -> str | None:
    if value is None:
        return None
    value = value.strip()
    if not value:
        return None
    if len(value) > max_length:
        raise ApiError(422, f"form field {what!r}: at most {max_length} printable characters")
    try:
        check_text(value)
    except ValueError as exc:
        raise ApiError(422, f"form field {what!r}: {exc}") from None
    return value


def _filename(name: str | None, default: str) -> str:
    """The upload's base name, printable and short: it appears in error messages."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c.isprintable()).strip()[:100]
    return base or default


def _conditions(raw: str | None) -> dict[str, Any]:
    """The ``conditions`` form field as a checked object; refused before anything is stored."""
    if raw is None or not raw.strip():
        return {}
    if len(raw) > MAX_CONDITIONS_CHARS:
        raise ApiError(
            422, f"form field 'conditions': longer than {MAX_CONDITIONS_CHARS} characters"
        )
    depth = json_nesting_depth(raw)
    if depth > MAX_CONDITIONS_DEPTH:
        raise ApiError(
            422, f"form field 'conditions': nested deeper than {MAX_CONDITIONS_DEPTH} levels"
        )
    try:
        value = json.loads(raw, parse_constant=_no_constant)
    except ValueError as exc:
        raise ApiError(422, f"form field 'conditions' is not valid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise ApiError(422, "form field 'conditions' must be a JSON object")
    from pydantic import TypeAdapter, ValidationError

    try:
        return TypeAdapter(FreeObject).validate_python(value)
    except ValidationError as exc:
        msg = exc.errors()[0].get("msg", "invalid")
        raise ApiError(422, f"form field 'conditions': {msg}") from None


def _no_constant(token: str) -> float:
    raise ValueError(f"{token} is not allowed")


def _mapping(value: str | None, device: Device) -> str | dict[str, str] | None:
    if value is not None:
        return value
    m = device.axis_mapping
    if isinstance(m, dict):
        spec = m.get("spec")
        return spec if isinstance(spec, str) else {str(k): str(v) for k, v in m.items()}
    return None


def _fingerprint(
    fmt: str, poses_file: tuple[str, bytes], frames_file: tuple[str, Any], opts: dict[str, Any]
) -> str:
    """SHA-256 of everything the request asks for: both files' bytes and every option.

    File names are left out (a retry from another folder is the same import)."""
    h = hashlib.sha256()
    frames = frames_file[1]
    for part in (hashlib.sha256(poses_file[1]).digest(), _sha256_of(frames)):
        h.update(part)
    canonical = json.dumps({"format": fmt, **opts}, sort_keys=True, separators=(",", ":"))
    h.update(canonical.encode())
    return h.hexdigest()


def _sha256_of(data: bytes | BinaryIO) -> bytes:
    if isinstance(data, bytes | bytearray):
        return hashlib.sha256(data).digest()
    h = hashlib.sha256()
    data.seek(0)
    while chunk := data.read(1 << 20):
        h.update(chunk)
    data.seek(0)
    return h.digest()


def _replay(db: Any, sess: QASession, fingerprint: str) -> JSONResponse:
    """The first session's answer for a matching retry; 409 when the request differs."""
    stored = (sess.analysis_options or {}).get("request_sha256")
    if stored is not None and stored != fingerprint:
        raise ApiError(
            409,
            f"Idempotency-Key already used for session {sess.id} with different files or "
            "options; send a new key for a different import",
            "idempotency_mismatch",
        )
    body = session_out(db, [sess])[0].model_dump(mode="json")
    return JSONResponse(body, status_code=200, headers={"Idempotent-Replay": "true"})


def _existing(db: DbSession, device_id: int, key: str, fingerprint: str) -> JSONResponse | None:
    sess = repo.find_session_by_idempotency_key(db, device_id, key)
    if sess is None:
        return None
    return _replay(db, sess, fingerprint)


def _offset(value: float | None) -> float | None:
    if value is None:
        return None
    if not math.isfinite(value) or abs(value) > MAX_TIME_OFFSET_S:
        raise ApiError(
            422, f"form field 'time_offset_s': a finite number of seconds, at most "
            f"{MAX_TIME_OFFSET_S:g} in magnitude"
        )  # fmt: skip
    return float(value)


@router.post(
    "/devices/{device_id}/imports",
    response_model=SessionOut,
    status_code=201,
    summary="Import a recorded session and analyse it",
    responses={
        200: {"description": "a retry with a known Idempotency-Key: the first session"},
        409: {
            "model": ErrorOut,
            "description": "the Idempotency-Key was used with other files or options "
            "(code idempotency_mismatch)",
        },
        **errors(s413="The upload, or its poses.csv, exceeds the size limit"),
    },
)
async def import_session(
    device_id: Id,
    request: Request,
    user: Operator,
    poses: Annotated[UploadFile, File(description="poses.csv")],
    frames: Annotated[UploadFile, File(description="the tracker recording, in `format`")],
    format: Annotated[str, Form()] = "trackqa",
    transform: Annotated[str | None, Form()] = None,
    mapping: Annotated[str | None, Form()] = None,
    columns: Annotated[str | None, Form()] = None,
    profile: Annotated[str, Form()] = "srs",
    profile_version: Annotated[Version | None, Form()] = None,
    method: Annotated[Method, Form()] = Method.JOINT,
    protocol: Annotated[str | None, Form()] = None,
    conditions: Annotated[str | None, Form()] = None,
    time_offset_s: Annotated[
        float | None,
        Form(description="clock offset of the frames against the poses; empty: estimate it"),
    ] = None,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")] = None,
) -> Any:
    fmt = format.strip().lower()
    if fmt not in FORMATS:
        raise ApiError(422, f"unknown format {format[:20]!r}; expected one of {', '.join(FORMATS)}")
    key = _text_field(idempotency_key, "Idempotency-Key", MAX_KEY_LENGTH)
    poses_raw = await poses.read(MAX_POSES_BYTES + 1)
    if len(poses_raw) > MAX_POSES_BYTES:
        raise ApiError(413, f"poses.csv is larger than {MAX_POSES_BYTES} bytes", "file_too_large")
    # The upload stays in its spooled temporary file: frames.csv, PLUS and generic CSV are
    # parsed from it in pieces, the other formats are read whole only in the worker
    # thread, under the limit on concurrent analyses.
    frames_raw: BinaryIO = frames.file
    return await _limited(
        request,
        _import,
        request,
        user,
        device_id,
        key,
        fmt,
        (_filename(poses.filename, "poses.csv"), poses_raw),
        (_filename(frames.filename, "frames"), frames_raw),
        {
            "transform": _text_field(transform, "transform"),
            "mapping": _text_field(mapping, "mapping"),
            "columns": _text_field(columns, "columns", 2000),
            "profile": _text_field(profile, "profile", 100) or "srs",
            "profile_version": profile_version,
            "method": method,
            "protocol": _text_field(protocol, "protocol", 100),
            "conditions": _conditions(conditions),
            "time_offset_s": _offset(time_offset_s),
        },
    )


async def _limited(request: Request, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` in a thread, at most ``analysis_concurrency`` at once per process: the
    imports waiting their turn hold neither a thread nor a database connection, so the
    rest of the API (``/health`` included) keeps answering."""
    import anyio.to_thread

    limiter = getattr(request.app.state, "analysis_limiter", None)
    return await anyio.to_thread.run_sync(partial(fn, *args), limiter=limiter)


def _parse(
    fmt: str,
    poses_file: tuple[str, bytes],
    frames_file: tuple[str, Any],
    opts: dict[str, Any],
    device: Device,
) -> tuple[Any, Any]:
    from app.importers import ImportFormatError, import_frames
    from app.importers.csvfiles import CsvFormatError, parse_frames_csv_file, parse_poses_csv

    try:
        pose_table = parse_poses_csv(poses_file[1], name=poses_file[0])
        if fmt == "trackqa":
            frame_set = parse_frames_csv_file(frames_file[1], name=frames_file[0])
        else:
            # the spooled upload itself: PLUS and generic CSV read it in pieces, the
            # others whole
            frame_set = import_frames(
                fmt,
                frames_file[1],
                transform=opts["transform"],
                mapping=_mapping(opts["mapping"], device) if fmt != "plus" else None,
                columns=opts["columns"],
                name=frames_file[0],
            ).frames
    except (CsvFormatError, ImportFormatError, ValueError, csv.Error) as exc:
        message = str(exc).splitlines()[0] if str(exc) else "invalid file"
        raise ApiError(422, message, "bad_file") from None
    return pose_table, frame_set


def _import(
    request: Request,
    user: Any,
    device_id: int,
    key: str | None,
    fmt: str,
    poses_file: tuple[str, bytes],
    frames_file: tuple[str, Any],
    opts: dict[str, Any],
) -> Any:
    from app.jobs.worker import import_session

    database = request.app.state.db
    fingerprint = _fingerprint(fmt, poses_file, frames_file, opts)
    with database.session() as db:
        device = repo.find(db, Device, device_id)
        if device is None:
            raise not_found("device", device_id)
        if key is not None:
            replay = _existing(db, device_id, key, fingerprint)
            if replay is not None:
                return replay
        pose_table, frame_set = _parse(fmt, poses_file, frames_file, opts, device)
        if opts["protocol"] is not None:
            protocol = repo.resolve_protocol(db, opts["protocol"])
            pose_table.extra["protocol"] = {"name": protocol.name, "version": protocol.version}
    worker = getattr(request.app.state, "worker", None)
    run = worker.import_session if worker is not None else partial(import_session, database)
    outcome = run(
        device_id=device_id,
        poses=pose_table,
        frames=frame_set,
        profile_name=opts["profile"],
        profile_version=opts["profile_version"],
        conditions=opts["conditions"],
        analysis_options={
            "method": opts["method"],
            **({} if opts["time_offset_s"] is None else {"time_offset_s": opts["time_offset_s"]}),
            "request_sha256": fingerprint,
        },
        requested_by_id=user.id,
        idempotency_key=key,
        source_format=fmt,
    )
    with database.session() as db:
        sess = repo.get(db, QASession, outcome.session_id)
        if not outcome.created:  # a concurrent retry with the same key stored it first
            return _replay(db, sess, fingerprint)
        body = session_out(db, [sess])[0]
    if outcome.status != SessionStatus.COMPLETED:
        return error_response(
            422,
            f"session {outcome.session_id} stored, but its analysis failed: "
            f"{outcome.failure_reason}",
            "analysis_failed",
            session_id=outcome.session_id,
        )
    return body
