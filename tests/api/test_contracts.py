"""The API publishes its vocabulary and the result document as schema, and keeps to them."""

from __future__ import annotations

from pathlib import Path

from app.api.vocab_js import vocab_js
from app.cli import main as cli_main
from app.contracts.result import ResultDocument
from app.core.vocab import Axis, Phase, VerdictStatus
from app.records import document_sha256
from app.storage.vocab import TERMINAL_STATUSES, ReviewState, Role, SessionStatus
from tests.api.conftest import Api
from tests.recordings import simulate_recording

ROOT = Path(__file__).resolve().parents[2]


def _ref(schema: dict) -> str:
    """The component a property points at (directly, or as the non-null arm of anyOf)."""
    if "$ref" in schema:
        return schema["$ref"].rsplit("/", 1)[1]
    (arm,) = [a for a in schema["anyOf"] if a.get("type") != "null"]
    return _ref(arm)


def test_the_vocabularies_are_enums_in_the_openapi_schema(api: Api) -> None:
    spec = api.client.get("/api/v1/openapi.json").json()
    comps = spec["components"]["schemas"]
    out = comps["SessionOut"]["properties"]
    assert _ref(out["status"]) == "SessionStatus" and _ref(out["verdict"]) == "VerdictStatus"
    assert _ref(out["review"]) == "ReviewState"
    assert _ref(comps["UserOut"]["properties"]["role"]) == "Role"
    assert comps["SessionStatus"]["enum"] == [s.value for s in SessionStatus]
    assert comps["SessionStatus"]["x-terminal"] == [s.value for s in TERMINAL_STATUSES]
    assert comps["VerdictStatus"]["enum"] == ["ok", "tolerance", "action"]
    assert comps["Role"]["enum"] == [r.value for r in Role]
    assert comps["ReviewState"]["enum"] == [r.value for r in ReviewState]
    assert comps["Phase"]["enum"] == [p.value for p in Phase]
    assert list(comps["Six"]["properties"]) == [a.value for a in Axis]
    ok = spec["paths"]["/api/v1/sessions/{session_id}/result"]["get"]["responses"]["200"]
    assert _ref(ok["content"]["application/json"]["schema"]) == "ResultDocument"
    assert _ref(comps["ResultOut"]["properties"]["document"]) == "ResultDocument"


def test_the_frontend_vocabulary_is_generated_from_the_schema(api: Api, capsys) -> None:
    spec = api.client.get("/api/v1/openapi.json").json()
    checked_in = (ROOT / "frontend" / "js" / "vocab.js").read_text(encoding="utf-8")
    assert checked_in == vocab_js(spec), "regenerate: trackqa schema vocab-js"
    assert 'export const VerdictStatus = Object.freeze(["ok", "tolerance", "action"]);' in (
        checked_in
    )
    assert cli_main(["schema", "vocab-js"]) == 0
    assert capsys.readouterr().out == checked_in
    # A changed value set changes the file: the comparison above can fail.
    spec["components"]["schemas"]["SessionStatus"]["x-terminal"].append("paused")
    assert vocab_js(spec) != checked_in


def test_a_served_result_is_the_model_and_keeps_its_hash(api: Api, tmp_path: Path) -> None:
    simulate_recording(tmp_path, seed=5)
    dev = api.post("/api/v1/devices", "physicist", json={"name": "cam", "kind": "ir"}).json()
    files = {n: (n, (tmp_path / n).read_bytes(), "text/csv") for n in ("poses.csv", "frames.csv")}
    r = api.post(f"/api/v1/devices/{dev['id']}/imports", "operator", files={
        "poses": files["poses.csv"], "frames": files["frames.csv"]})  # fmt: skip
    assert r.status_code == 201, r.text
    sess = r.json()
    assert sess["status"] == SessionStatus.COMPLETED and sess["verdict"] in list(VerdictStatus)
    doc = api.get(f"/api/v1/sessions/{sess['id']}/result", "viewer").json()
    model = ResultDocument.model_validate(doc)
    assert model.to_dict() == doc
    assert document_sha256(doc) == doc["content_sha256"]
    # The versioned view goes through the model (response_model) and changes nothing.
    rid = sess["result_id"]
    one = api.get(f"/api/v1/sessions/{sess['id']}/results/{rid}", "viewer").json()
    assert one["document"] == doc
    assert document_sha256(one["document"]) == one["content_sha256"]


def test_openapi_shows_both_ways_to_authenticate(api: Api) -> None:
    spec = api.client.get("/api/v1/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert schemes["bearer"]["type"] == "http" and schemes["bearer"]["scheme"] == "bearer"
    assert schemes["cookie"] == {**schemes["cookie"], "type": "apiKey", "in": "cookie",
                                 "name": "trackqa_session"}  # fmt: skip
    assert spec["paths"]["/api/v1/sessions"]["get"]["security"] == [{"bearer": []}, {"cookie": []}]
    assert "security" not in spec["paths"]["/api/v1/auth/login"]["post"]


def test_the_token_is_stamped_after_the_response_in_its_own_transaction(api: Api) -> None:
    from sqlalchemy import update

    from app.storage.models import ApiToken

    with api.db.transaction() as s:
        s.execute(update(ApiToken).values(last_used_at=None))
    r = api.get("/api/v1/auth/me", "viewer")
    assert r.status_code == 200 and r.json()["role"] == "viewer"
    with api.db.session() as s:
        stamped = {t.user_id: t.last_used_at for t in s.query(ApiToken)}
    assert stamped[api.users["viewer"]] is not None  # the background task ran
    assert stamped[api.users["admin"]] is None  # only the token that was used
    # A malformed Authorization header is refused, not taken for "no header".
    bad = api.client.get("/api/v1/auth/me", headers={"Authorization": "Basic eA=="})
    assert bad.status_code == 401 and "malformed Authorization" in bad.json()["detail"]


def test_the_frontend_reads_exact_field_names() -> None:
    """The guesses the pages used to make (names the API never sends) stay gone."""
    guesses = ("completed_at", "?.results", "p.timestamp", "body.error", "body.message",
               "session_status", "pose_k", ".frequency_days", "lights_on")  # fmt: skip
    for path in sorted((ROOT / "frontend" / "js").rglob("*.js")):
        text = path.read_text(encoding="utf-8")
        found = [g for g in guesses if g in text]
        assert not found, f"{path.name}: {found}"
