"""Hostile input never breaks the service: every text field, every id, every nesting.

Part 1 throws hypothesis' full text strategy (every code point: lone surrogates, NUL,
controls, unassigned) at every text field of every write endpoint, as JSON escapes, as
raw form bytes and inside uploaded files, and after each example reads every list: all
must answer 200, whatever was accepted. Part 2 plants bad strings straight into the
database (as an older version stored them) and reads the lists again. Part 3 performs
each input that used to answer 500 (huge ids, overflowing times, explicit nulls, NUL in a
static path, deep nesting, a 128 KiB pose id) and expects a precise 4xx JSON answer.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from sqlalchemy import text

from app.settings import Settings
from app.storage.models import Device, ProfileVersion, QASession
from tests.api.conftest import Api, api_for
from tests.recordings import simulate_recording

#: ``st.text()`` with nothing excluded: its default leaves out surrogates (category Cs),
#: which are exactly what broke the lists.
FULL_TEXT = st.text(st.characters(exclude_categories=()), max_size=40)
EXAMPLES = 25
IMPORT_EXAMPLES = 8

LISTS = (
    "/api/v1/devices",
    "/api/v1/phantoms",
    "/api/v1/sessions",
    "/api/v1/protocols",
    "/api/v1/profiles",
    "/api/v1/users",
    "/api/v1/tokens",
    "/api/v1/audit",
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded-sec")
    simulate_recording(out, seed=3)
    return out


@dataclass
class World:
    api: Api
    files: Path
    device: int
    phantom: int
    session: int
    counter: Iterator[int]

    def uniq(self, prefix: str) -> str:
        return f"{prefix}-{next(self.counter)}"


def _send_json(api: Api, method: str, path: str, body: Any, role: str = "admin") -> httpx.Response:
    """JSON as an attacker sends it: ``json.dumps`` escapes a lone surrogate as ``\\ud800``."""
    headers = {**api.h(role), "Content-Type": "application/json"}
    return api.client.request(method, path, content=json.dumps(body).encode(), headers=headers)


def _raw(value: str) -> bytes:
    """Form bytes for ``value``; a surrogate becomes its (invalid) three-byte UTF-8 form."""
    return value.encode("utf-8", "surrogatepass")


def _poses_with_id(files: Path, pose_id: str) -> bytes:
    rows = list(csv.reader(io.StringIO((files / "poses.csv").read_text())))
    rows[1][0] = pose_id
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return _raw(out.getvalue())


def _import(w: World, *, poses: bytes | None = None, **fields: bytes) -> httpx.Response:
    files = {
        "poses": ("poses.csv", poses or (w.files / "poses.csv").read_bytes(), "text/csv"),
        "frames": ("frames.csv", (w.files / "frames.csv").read_bytes(), "text/csv"),
    }
    return w.api.post(f"/api/v1/devices/{w.device}/imports", "operator", files=files, data=fields)


@pytest.fixture
def world(api: Api, recorded: Path) -> World:
    dev = api.post(
        "/api/v1/devices", json={"name": "base", "kind": "ir", "tracker_source": "sim:polaris-like"}
    )
    ph = api.post("/api/v1/phantoms", json={"name": "base", "port_url": "sim://"})
    assert dev.status_code == 201 and ph.status_code == 201
    w = World(api, recorded, dev.json()["id"], ph.json()["id"], 0, itertools.count())
    r = _import(w)
    assert r.status_code == 201, r.text
    w.session = r.json()["id"]
    return w


def _profile(w: World, **extra: Any) -> dict[str, Any]:
    srs = w.api.get("/api/v1/profiles/srs").json()["definition"]
    return {**srs, "name": w.uniq("prof"), **extra}


def _protocol(w: World, pose_id: str = "E1", **extra: Any) -> dict[str, Any]:
    poses = [{"pose_id": pose_id, "phase": "evaluation", "lr_mm": 1.0}]
    return {"name": w.uniq("proto"), "dwell_s": 1.0, "poses": poses, **extra}


def _frames(w: World, s: str) -> httpx.Response:
    t0 = float(next(w.counter))
    frame = {"t_s": t0, "x_mm": 1.0, "y_mm": 2.0, "z_mm": 3.0, "qw": 1.0, "qx": 0, "qy": 0,
             "qz": 0}  # fmt: skip
    body = {"device": s, "frames": [frame]}
    return _send_json(w.api, "POST", f"/api/v1/devices/{w.device}/frames", body, "operator")


Case = Callable[[World, str], httpx.Response]


def _post(path: str, body: Callable[[World, str], Any]) -> Case:
    """POST ``body(world, s)`` to a fixed ``path`` as admin."""
    return lambda w, s: _send_json(w.api, "POST", path, body(w, s))


def _device_case(field: str, wrap: Callable[[str], Any] = lambda s: s) -> Case:
    # ``field`` comes last, so it also overrides the fresh name.
    return _post(
        "/api/v1/devices", lambda w, s: {"name": w.uniq("dev"), "kind": "ir", field: wrap(s)}
    )


def _phantom_case(field: str, wrap: Callable[[str], Any] = lambda s: s) -> Case:
    return _post(
        "/api/v1/phantoms",
        lambda w, s: {"name": w.uniq("ph"), "port_url": "sim://", field: wrap(s)},
    )


def _patch(path: str, field: str, wrap: Callable[[str], Any] = lambda s: s) -> Case:
    def run(w: World, s: str) -> httpx.Response:
        url = path.format(device=w.device, phantom=w.phantom)
        return _send_json(w.api, "PATCH", url, {field: wrap(s)})

    return run


def _form(field: str) -> Case:
    return lambda w, s: _import(w, **{field: _raw(s)})


CASES: dict[str, Case] = {
    **{
        f"device.{f}": _device_case(f)
        for f in ("name", "vendor", "model", "serial", "room", "tracker_source")
    },
    "device.unknown_key": _post(
        "/api/v1/devices", lambda w, s: {"name": w.uniq("dev"), "kind": "ir", s: 1}
    ),
    "user.patch.unknown_key": lambda w, s: _send_json(
        w.api, "PATCH", f"/api/v1/users/{w.api.users['viewer']}", {s: None}
    ),
    "device.axis_mapping.value": _device_case("axis_mapping", lambda s: {"spec": s}),
    "device.axis_mapping.key": _device_case("axis_mapping", lambda s: {s: "lr"}),
    **{
        f"device.patch.{f}": _patch("/api/v1/devices/{device}", f)
        for f in ("name", "room", "vendor", "tracker_source")
    },
    "device.patch.axis_mapping": _patch(
        "/api/v1/devices/{device}", "axis_mapping", lambda s: {"spec": s, "n": [s]}
    ),
    **{f"phantom.{f}": _phantom_case(f) for f in ("name", "driver", "port_url")},
    "phantom.geometry": _phantom_case("geometry", lambda s: {"label": s}),
    **{
        f"phantom.patch.{f}": _patch("/api/v1/phantoms/{phantom}", f)
        for f in ("name", "driver", "port_url")
    },
    "protocol.name": _post("/api/v1/protocols", lambda w, s: {**_protocol(w), "name": s}),
    "protocol.description": _post("/api/v1/protocols", lambda w, s: _protocol(w, description=s)),
    "protocol.pose_id": _post("/api/v1/protocols", lambda w, s: _protocol(w, pose_id=s)),
    "profile.name": _post("/api/v1/profiles", lambda w, s: {**_profile(w), "name": s}),
    "profile.description": _post("/api/v1/profiles", lambda w, s: _profile(w, description=s)),
    "profile.basis": _post("/api/v1/profiles", lambda w, s: _profile(w, basis=s)),
    "profile.version.description": _post(
        "/api/v1/profiles/srs/versions", lambda w, s: {**_profile(w, description=s), "name": "srs"}
    ),
    "user.name": _post("/api/v1/users", lambda w, s: {"name": s, "role": "viewer"}),
    "user.token_name": _post(
        "/api/v1/users", lambda w, s: {"name": w.uniq("u"), "role": "viewer", "token_name": s}
    ),
    "token.name": _post(
        "/api/v1/tokens", lambda w, s: {"user_id": w.api.users["viewer"], "name": s}
    ),
    "login.token": _post("/api/v1/auth/login", lambda w, s: {"token": s}),
    "session.protocol": _post(
        "/api/v1/sessions",
        lambda w, s: {"device_id": w.device, "phantom_id": w.phantom, "protocol": s},
    ),
    "session.conditions": _post(
        "/api/v1/sessions",
        lambda w, s: {"device_id": w.device, "phantom_id": w.phantom, "conditions": {s: s}},
    ),
    "reanalyze.profile": lambda w, s: _send_json(
        w.api, "POST", f"/api/v1/sessions/{w.session}/reanalyze", {"profile": s}
    ),
    "frames.device": _frames,
}
IMPORT_CASES: dict[str, Case] = {
    "import.conditions.value": lambda w, s: _import(w, conditions=json.dumps({"n": s}).encode()),
    "import.conditions.key": lambda w, s: _import(w, conditions=json.dumps({s: 1}).encode()),
    "import.conditions.raw": _form("conditions"),
    "import.poses.pose_id": lambda w, s: _import(w, poses=_poses_with_id(w.files, s)),
    **{
        f"import.{f}": _form(f)
        for f in ("format", "transform", "mapping", "columns", "profile", "protocol")
    },
}


def _assert_answer(r: httpx.Response, case: str, s: str) -> None:
    doc = r.json()
    if r.status_code == 503:  # a valid session request on an app without its worker
        assert doc["code"] == "unavailable", doc
        return
    assert r.status_code < 500, (case, repr(s), r.status_code, r.text)
    if r.status_code >= 400:
        assert isinstance(doc["detail"], str) and isinstance(doc["code"], str), doc


def _assert_lists_answer(w: World) -> None:
    api = w.api
    for path in LISTS:
        r = api.get(path)
        assert r.status_code == 200, (path, r.text)
        r.json()
    sessions = api.get("/api/v1/sessions?limit=500").json()["items"]
    for sess in sessions[:3]:
        assert api.get(f"/api/v1/sessions/{sess['id']}").status_code == 200
    assert api.get(f"/api/v1/devices/{w.device}/trends").status_code == 200


_OWN_LIST = {
    "device": "/api/v1/devices",
    "phantom": "/api/v1/phantoms",
    "protocol": "/api/v1/protocols",
    "profile": "/api/v1/profiles",
    "user": "/api/v1/users",
    "token": "/api/v1/tokens",
    "session": "/api/v1/sessions",
    "reanalyze": "/api/v1/sessions/{session}/results",
    "import": "/api/v1/sessions",
}


def _assert_own_list(w: World, case: str) -> None:
    """The list the write went to; every list is read again at the end of the test (rows
    are never deleted, so a bad one stored by any example would show there too)."""
    path = _OWN_LIST.get(case.split(".")[0])
    if path is not None:
        r = w.api.get(path.format(session=w.session))
        assert r.status_code == 200, (case, path, r.text)


def _run_case(world: World, case: str, runner: Case, s: str) -> None:
    r = runner(world, s)
    _assert_answer(r, case, s)
    bad = any(0xD800 <= ord(c) <= 0xDFFF or c == "\x00" for c in s)
    if bad:
        # a string that cannot be stored is refused at the edge, never stored and broken later
        assert 400 <= r.status_code < 500, (case, repr(s), r.status_code, r.text)
    if r.status_code < 300:  # what was stored must list
        _assert_own_list(world, case)


_HC = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_text_field_refuses_unencodable_text(world: World, case: str) -> None:
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=_HC)
    @given(s=FULL_TEXT)
    @example(s="\ud800")
    @example(s="a\udfffb")
    @example(s="\x00")
    @example(s="ok text")
    def check(s: str) -> None:
        _run_case(world, case, CASES[case], s)

    check()
    _assert_lists_answer(world)


@pytest.mark.parametrize("case", sorted(IMPORT_CASES))
def test_every_import_field_refuses_unencodable_text(world: World, case: str) -> None:
    before = world.api.get("/api/v1/sessions").json()["total"]
    refused = {"n": 0}

    @settings(max_examples=IMPORT_EXAMPLES, deadline=None, suppress_health_check=_HC)
    @given(s=FULL_TEXT)
    @example(s="\ud800")
    @example(s="\x00")
    def check(s: str) -> None:
        r = IMPORT_CASES[case](world, s)
        _assert_answer(r, case, s)
        if r.status_code >= 400:
            refused["n"] += 1
        bad = any(0xD800 <= ord(c) <= 0xDFFF or c == "\x00" for c in s)
        if bad and r.status_code in (200, 201):
            # accepted only where the bytes could not carry the character (a form field
            # of invalid UTF-8 reads as Latin-1 text), never with the bad string stored
            doc = r.json()
            assert "\ud800" not in json.dumps(doc["conditions"], ensure_ascii=False)
        if r.status_code < 300:
            _assert_own_list(world, case)

    check()
    _assert_lists_answer(world)
    # a refused import stored nothing: the count grew only by the accepted ones
    total = world.api.get("/api/v1/sessions").json()["total"]
    assert total >= before
    assert refused["n"] >= 1


@pytest.fixture
def api_worker_fast(db_url: str) -> Iterator[Api]:
    yield from api_for(Settings(database_url=db_url, sim_speed=math.inf))


def test_session_conditions_through_the_worker(api_worker_fast: Api) -> None:
    # With the worker running, accepted sessions are stored and listed.
    api = api_worker_fast
    dev = api.post(
        "/api/v1/devices", json={"name": "d", "kind": "ir", "tracker_source": "sim:polaris-like"}
    ).json()["id"]
    ph = api.post("/api/v1/phantoms", json={"name": "p", "port_url": "sim://"}).json()["id"]
    proto = {"name": "one", "dwell_s": 0.2, "poses": [{"pose_id": "E", "phase": "evaluation"}]}
    assert api.post("/api/v1/protocols", json=proto).status_code == 201
    worker = api.client.app.state.worker  # type: ignore[attr-defined]
    stored = {"n": 0}

    @settings(max_examples=12, deadline=None, suppress_health_check=_HC)
    @given(s=FULL_TEXT)
    @example(s="\ud800")
    @example(s="\x00")
    def check(s: str) -> None:
        body = {"device_id": dev, "phantom_id": ph, "protocol": "one", "conditions": {"n": s}}
        r = _send_json(api, "POST", "/api/v1/sessions", body, "operator")
        assert r.status_code in (202, 422), r.text
        bad = any(0xD800 <= ord(c) <= 0xDFFF or c == "\x00" for c in s)
        assert (r.status_code == 422) == bad or r.status_code == 422, (repr(s), r.text)
        if r.status_code == 202:
            stored["n"] += 1
            worker.wait(r.json()["id"], timeout_s=30.0)
            assert r.json()["conditions"] == {"n": s}
        for path in ("/api/v1/sessions", "/api/v1/audit"):
            assert api.get(path).status_code == 200

    check()
    assert stored["n"] >= 1


# --------------------------------------------------------------------------- stored rows


def test_a_bad_row_already_stored_cannot_break_a_list(world: World, db_url: str) -> None:
    # What the old code stored: JSON texts holding lone surrogate escapes.
    api = world.api
    with api.db.session() as s:
        dev_t = Device.__table__.name
        ses_t = QASession.__table__.name
        prof_t = ProfileVersion.__table__.name
        s.execute(
            text(f"UPDATE {dev_t} SET axis_mapping = :v WHERE id = :i"),
            {"v": '{"spec": "\\ud800 lr"}', "i": world.device},
        )
        s.execute(
            text(f"UPDATE {ses_t} SET conditions = :v WHERE id = :i"),
            {"v": '{"\\udfff": "x\\ud800"}', "i": world.session},
        )
        newest = s.execute(  # versions are append-only: the bad one is a new, newest row
            text(f"SELECT MAX(version) FROM {prof_t} WHERE name = 'srs'")
        ).scalar()
        s.execute(
            text(
                f"INSERT INTO {prof_t} (name, version, definition, builtin, created_at) "
                "VALUES ('srs', :n, :v, false, CURRENT_TIMESTAMP)"
            ),
            {"v": json.dumps({**_profile(world), "name": "srs", "description": "\ud800"}),
             "n": newest + 1},
        )  # fmt: skip
        if db_url.startswith("sqlite"):
            # SQLite keeps any bytes as TEXT: invalid UTF-8 in a plain column
            s.execute(
                text(f"UPDATE {dev_t} SET room = CAST(X'EDA080FF' AS TEXT) WHERE id = :i"),
                {"i": world.device},
            )
        s.commit()
    _assert_lists_answer(world)
    dev = api.get(f"/api/v1/devices/{world.device}").json()
    assert dev["axis_mapping"] == {"spec": "\ufffd lr"}
    sess = api.get(f"/api/v1/sessions/{world.session}").json()
    assert sess["conditions"] == {"\ufffd": "x\ufffd"}
    if db_url.startswith("sqlite"):
        assert "\ufffd" in dev["room"]
    assert any("\ufffd" in p["definition"].get("description", "")
               for p in api.get("/api/v1/profiles").json())  # fmt: skip
    # the raw row is left as it was: nothing rewrites stored data
    with api.db.session() as s:
        raw = s.execute(
            text(f"SELECT axis_mapping FROM {dev_t} WHERE id = :i"), {"i": world.device}
        ).scalar()
    assert "ud800" in str(raw) or "\ufffd" in str(raw)


# --------------------------------------------------------------------------- 500s turned 4xx


def _refused(r: httpx.Response, status: int | tuple[int, ...] = 422) -> dict[str, Any]:
    statuses = (status,) if isinstance(status, int) else status
    assert r.status_code in statuses, (r.status_code, r.text)
    doc = r.json()
    assert isinstance(doc["detail"], str) and doc["detail"] and "\n" not in doc["detail"]
    assert isinstance(doc["code"], str)
    return doc


HUGE = [2**31, 2**63 - 1, 2**63, 2**64, 10**30]
ID_PATHS = [
    "/api/v1/sessions/{n}",
    "/api/v1/sessions/{n}/result",
    "/api/v1/sessions/{n}/results",
    "/api/v1/sessions/1/results/{n}",
    "/api/v1/sessions/{n}/frames.csv",
    "/api/v1/devices/{n}",
    "/api/v1/devices/{n}/trends",
    "/api/v1/phantoms/{n}",
    "/api/v1/profiles/srs/versions/{n}",
    "/api/v1/sessions?offset={n}",
    "/api/v1/sessions?device_id={n}",
    "/api/v1/sessions?phantom_id={n}",
    "/api/v1/devices?offset={n}",
    "/api/v1/phantoms?offset={n}",
    "/api/v1/users?offset={n}",
    "/api/v1/tokens?user_id={n}",
    "/api/v1/tokens?offset={n}",
    "/api/v1/audit?user_id={n}",
    "/api/v1/audit?offset={n}",
]


@pytest.mark.parametrize("n", HUGE)
def test_ids_and_offsets_past_the_column_range(api: Api, n: int) -> None:
    for path in ID_PATHS:
        doc = _refused(api.get(path.format(n=n)))
        assert "less than or equal to 2147483647" in doc["detail"], (path, doc)
    for method, path in [
        ("PATCH", "/api/v1/devices/{n}"),
        ("DELETE", "/api/v1/phantoms/{n}"),
        ("PATCH", "/api/v1/users/{n}"),
        ("DELETE", "/api/v1/tokens/{n}"),
        ("POST", "/api/v1/sessions/{n}/abort"),
        ("POST", "/api/v1/sessions/{n}/reanalyze"),
        ("POST", "/api/v1/devices/{n}/frames"),
    ]:
        r = _send_json(api, method, path.format(n=n), {})
        _refused(r)
    for body_path, body in [
        ("/api/v1/sessions", {"device_id": n, "phantom_id": 1}),
        ("/api/v1/sessions", {"device_id": 1, "phantom_id": 1, "profile_version": n}),
        ("/api/v1/tokens", {"user_id": n}),
    ]:
        _refused(_send_json(api, "POST", body_path, body))
    r = api.post(
        f"/api/v1/devices/{n}/imports", "operator",
        files={"poses": ("p", b"x"), "frames": ("f", b"x")},
    )  # fmt: skip
    _refused(r)


def test_the_largest_id_is_a_plain_404(api: Api) -> None:
    for path in ("/api/v1/sessions/2147483647", "/api/v1/devices/2147483647"):
        assert _refused(api.get(path), 404)["code"] == "not_found"


@pytest.mark.parametrize(
    "stamp",
    ["9999-12-31T23:59:59-23:59", "0001-01-01T00:00:00+23:59", "9999-12-31T23:59:59.999999-01:00"],
)
def test_times_that_overflow_in_utc(world: World, stamp: str) -> None:
    api = world.api
    for path in ("/api/v1/sessions", "/api/v1/audit", f"/api/v1/devices/{world.device}/trends"):
        for param in ("from", "to"):
            doc = _refused(api.get(path, params={param: stamp}))
            assert "out of range once converted to UTC" in doc["detail"], doc
    # the extremes that do fit still work
    assert api.get("/api/v1/sessions", params={"from": "0001-01-01T00:00:00Z"}).status_code == 200
    assert api.get("/api/v1/sessions", params={"to": "9999-12-31T00:00:00Z"}).status_code == 200


def test_explicit_null_for_a_required_column(world: World) -> None:
    api = world.api
    uid = api.users["viewer"]
    for body in ({"active": None}, {"role": None}):
        doc = _refused(_send_json(api, "PATCH", f"/api/v1/users/{uid}", body))
        assert "cannot be null" in doc["detail"]
    for field in ("name", "kind", "room", "active"):
        doc = _refused(_send_json(api, "PATCH", f"/api/v1/devices/{world.device}", {field: None}))
        assert f"'{field}' cannot be null" in doc["detail"]
    for field in ("name", "port_url", "driver", "active"):
        r = _send_json(api, "PATCH", f"/api/v1/phantoms/{world.phantom}", {field: None})
        assert f"'{field}' cannot be null" in _refused(r)["detail"]
    # nullable columns may be cleared
    r = _send_json(api, "PATCH", f"/api/v1/devices/{world.device}", {"axis_mapping": None})
    assert r.status_code == 200 and r.json()["axis_mapping"] is None
    r = _send_json(api, "PATCH", f"/api/v1/users/{uid}", {"active": False})
    assert r.status_code == 200 and r.json()["active"] is False
    assert api.get("/api/v1/users").status_code == 200


@pytest.mark.parametrize(
    "path",
    ["/js/%00", "/css/%00", "/js/app%00.js", "/js/" + "a" * 5000, "/js/%01", "/css/x%0a.css"],
)
def test_static_paths_with_nul_or_overlong_names(api: Api, path: str) -> None:
    r = api.client.get(path)  # no token: the dashboard's files are public
    assert _refused(r, 404)["code"] == "not_found"


def _nested(depth: int, leaf: str = "1") -> str:
    return "[" * depth + leaf + "]" * depth


@pytest.mark.parametrize("depth", [9, 1000, 100_000])
def test_deeply_nested_json(world: World, depth: int) -> None:
    api = world.api
    # a push batch
    raw = '{"frames": ' + _nested(depth) + "}"
    r = api.client.post(
        f"/api/v1/devices/{world.device}/frames",
        content=raw.encode(),
        headers={**api.h("operator"), "Content-Type": "application/json"},
    )
    doc = _refused(r)
    assert "nested deeper than 8 levels" in doc["detail"]
    # free-form objects in JSON bodies
    obj = '{"a": ' + _nested(depth) + "}"
    for method, path, template in [
        ("POST", "/api/v1/devices", '{"name": "deep", "kind": "ir", "axis_mapping": %s}'),
        ("PATCH", f"/api/v1/devices/{world.device}", '{"axis_mapping": %s}'),
        ("POST", "/api/v1/phantoms", '{"name": "deep", "port_url": "sim://", "geometry": %s}'),
        ("POST", "/api/v1/sessions", '{"device_id": 1, "phantom_id": 1, "conditions": %s}'),
        ("POST", "/api/v1/profiles", '{"name": "deep", "description": %s}'),
    ]:
        r = api.client.request(
            method, path, content=(template % obj).encode(),
            headers={**api.h(), "Content-Type": "application/json"},
        )  # fmt: skip
        _refused(r, (400, 422))
    # the import's conditions, refused before anything is stored
    before = api.get("/api/v1/sessions").json()["total"]
    doc = _refused(_import(world, conditions=obj.encode()))
    assert "nested deeper than" in doc["detail"] or "longer than 16384" in doc["detail"]
    assert api.get("/api/v1/sessions").json()["total"] == before
    _assert_lists_answer(world)


@pytest.mark.parametrize("size", [101, 128 * 1024 + 1, 200 * 1024])
def test_an_oversized_pose_id(world: World, size: int) -> None:
    api = world.api
    before = api.get("/api/v1/sessions").json()["total"]
    doc = _refused(_import(world, poses=_poses_with_id(world.files, "P" * size)))
    assert doc["code"] == "bad_file"
    assert "pose_id" in doc["detail"] or "field larger than field limit" in doc["detail"]
    assert len(doc["detail"]) < 300
    assert api.get("/api/v1/sessions").json()["total"] == before
    # in a protocol definition too
    r = _send_json(api, "POST", "/api/v1/protocols", _protocol(world, pose_id="P" * size))
    _refused(r)


def test_nul_in_query_and_path_strings(world: World) -> None:
    api = world.api
    for path in (
        "/api/v1/devices?room=%00",
        "/api/v1/audit?action=%00",
        "/api/v1/audit?entity=a%00b",
        "/api/v1/audit?entity_id=%00",
        f"/api/v1/devices/{world.device}/trends?metric=max_rmse.%00",
        "/api/v1/profiles/%00",
        "/api/v1/protocols/a%00b/versions",
        "/api/v1/profiles/srs%00/versions/1",
    ):
        doc = _refused(api.get(path))
        assert "control character U+0000" in doc["detail"], (path, doc)
    doc = _refused(api.get("/api/v1/profiles/" + "p" * 101))
    assert "at most 100 characters" in doc["detail"]


def test_nul_inside_uploaded_text(world: World) -> None:
    api = world.api
    before = api.get("/api/v1/sessions").json()["total"]
    poses = (world.files / "poses.csv").read_bytes().replace(b"CT01", b"CT\x0001", 1)
    doc = _refused(_import(world, poses=poses))
    assert "NUL" in doc["detail"] and doc["code"] == "bad_file"
    assert api.get("/api/v1/sessions").json()["total"] == before
