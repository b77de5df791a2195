"""schemathesis over the whole OpenAPI schema, against a real server process, as an admin.

Every phase runs (examples, coverage, fuzzing, stateful) with every check, in deterministic
mode with a bounded number of examples per operation, so CI explores the same requests on
each run and the test takes a few minutes. It passes only with no server error and no
conformance failure: every status, header and body the server sends must be the one the
schema documents. Per-operation allowances for rules JSON Schema cannot express are in
``schemathesis.toml`` next to this file, each with its reason.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.storage.engine import Database
from tests.api.conftest import make_tokens
from tests.live_servers import serve

CONFIG = Path(__file__).with_name("schemathesis.toml")
#: Test cases per operation and phase; with ~47 operations this is about 1,500 requests.
MAX_EXAMPLES = 5
RUN_TIMEOUT_S = 540

pytestmark = [pytest.mark.slow, pytest.mark.timeout(RUN_TIMEOUT_S + 60)]


def _st() -> list[str]:
    script = Path(sys.executable).with_name("st")
    return [str(script)] if script.exists() else [sys.executable, "-m", "schemathesis.cli"]


def test_schemathesis_finds_nothing(db_url: str, tmp_path: Path) -> None:
    db = Database(db_url)
    try:
        tokens, _ = make_tokens(db)
    finally:
        db.dispose()
    report = tmp_path / "schemathesis.json"
    # Simulated sessions that the fuzzer starts finish at once (virtual time).
    with serve(db_url, tmp_path, TRACKQA_SIM_SPEED="inf") as srv:
        cmd = [
            *_st(),
            "--config-file",
            str(CONFIG),
            "run",
            f"{srv.base_url}/api/v1/openapi.json",
            "--header",
            f"Authorization: Bearer {tokens['admin']}",
            "--checks",
            "all",
            "--phases",
            "examples,coverage,fuzzing,stateful",
            "--max-examples",
            str(MAX_EXAMPLES),
            # one worker: hypothesis parses its filters' source, and two threads parsing at
            # once can trip CPython 3.11's "AST constructor recursion depth mismatch"
            "--workers",
            "1",
            "--generation-deterministic",
            # strings as UTF-8 can carry them: no lone surrogates
            "--generation-codec",
            "utf-8",
            "--request-timeout",
            "30",
            "--no-color",
            "--report",
            "json",
            "--report-json-path",
            str(report),
        ]
        started = time.monotonic()
        try:
            run = subprocess.run(
                cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=tmp_path
            )
        except subprocess.TimeoutExpired as exc:
            partial = (exc.stdout or b"")[-5000:]
            pytest.fail(f"schemathesis ran over {RUN_TIMEOUT_S} s; its last output:\n{partial!r}")
        elapsed = time.monotonic() - started
        server_log = srv.log()
    out = run.stdout + run.stderr
    summary = out[out.find("=== SUMMARY") :] if "=== SUMMARY" in out else out[-3000:]
    print(f"schemathesis took {elapsed:.0f} s\n{summary}")
    (tmp_path / "schemathesis.out").write_text(out)
    assert report.is_file(), out[-5000:]
    doc = json.loads(report.read_text())
    assert run.returncode == 0, f"schemathesis found problems:\n{out[-20000:]}"
    assert doc["complete"] and doc["failures"] == [] and doc["errors"] == []
    assert doc["operations"]["tested"] == doc["operations"]["total"] >= 40
    assert doc["phases"]["stateful"]["status"] == "success", doc["phases"]
    assert doc["test_cases"]["generated"] > 1000
    assert doc["test_cases"]["with_failures"] == 0
    assert "Traceback" not in server_log, server_log[-5000:]
