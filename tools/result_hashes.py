"""Content hashes of the result documents of fixed-seed simulated sessions.

A refactor must not change a single result. Run this before the change and save its output,
then run it after and compare::

    python tools/result_hashes.py > before.json
    # ... the change ...
    python tools/result_hashes.py --check before.json

Each line of the grid is one simulated session (protocol, tracker preset, seed, and the
simulator's options) analysed with one set of options, once by the analysis as the CLI
runs it and once stored and re-analysed through an SQLite database and read back as the
API serves it. The hash is SHA-256 of the document's canonical JSON (sorted keys, no
spaces, ASCII), computed here on its own so that it does not depend on the code under test.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

#: (protocol, preset, seed, simulator keywords, analysis options)
GRID: list[tuple[str, str, int, dict[str, Any], dict[str, Any]]] = [
    ("daily-quick", "polaris-like", 11, {}, {}),
    ("daily-quick", "polaris-like", 11, {}, {"method": "sequential"}),
    ("daily-quick", "hd-surface-like", 3, {}, {"reference": "achieved"}),
    ("daily-quick", "legacy-surface-like", 5, {"clock_offset_s": 0.8}, {}),
    ("daily-quick", "polaris-like", 7, {"clock_offset_s": 0.5}, {"time_offset_s": 0.5}),
    ("daily-quick", "hd-surface-like", 13, {"while_moving": "garbage"}, {}),
    ("daily-quick", "polaris-like", 17, {"pose_bias": {"E-si+5-none": [0, 0.7, 0, 0, 0, 0]}}, {}),
    ("paper-2016", "polaris-like", 1, {}, {}),
    ("paper-2016", "hd-surface-like", 2, {}, {"min_valid_fraction": 0.5}),
    ("paper-2016", "legacy-surface-like", 4, {"move": "realistic"}, {"method": "sequential"}),
    ("paper-2016-corners", "polaris-like", 6, {}, {}),
    ("paper-2016-adaptive", "hd-surface-like", 8, {}, {}),
    ("paper-2016-crb", "polaris-like", 9, {}, {}),
]
#: The profile per line, beside the default "srs".
PROFILES = {5: "conventional", 9: "conventional"}


def canonical_sha256(document: dict[str, Any]) -> str:
    body = {k: v for k, v in document.items() if k != "content_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _session(protocol: str, preset: str, seed: int, sim: dict[str, Any]) -> Any:
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session

    return simulate_session(get_protocol(protocol), preset, seed=seed, **sim)


def _stored(db: Any, device_id: int, session: Any, profile: str, opts: dict[str, Any]) -> str:
    """Import, analyse and read back the current document as the API serves it."""
    from app.jobs.service import import_session
    from app.storage import repository as repo

    out = import_session(
        db,
        device_id=device_id,
        poses=session.poses,
        frames=session.frames,
        profile_name=profile,
        analysis_options=opts,
    )
    with db.session() as s:
        text = repo.current_document_json(s, out.session_id)
    if text is None:
        return f"no result: {out.status} {out.failure_reason}"
    doc = json.loads(text)
    real = canonical_sha256(doc)
    if doc.get("content_sha256") != real:
        return f"stored hash {doc.get('content_sha256')} is not the document's {real}"
    return real


def hashes() -> dict[str, dict[str, str]]:
    from app.jobs.analysis import run_analysis
    from app.storage.engine import Database
    from app.storage.migrations import init_db
    from app.storage.models import Device

    out: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'hashes.db'}"
        init_db(url)
        db = Database(url)
        with db.transaction() as s:
            dev = Device(name="hash-check", kind="ir")
            s.add(dev)
            s.flush()
            device_id = dev.id
        for i, (protocol, preset, seed, sim, opts) in enumerate(GRID):
            key = f"{i:02d} {protocol} {preset} seed={seed} sim={sim} opts={opts}"
            profile = PROFILES.get(i, "srs")
            session = _session(protocol, preset, seed, sim)
            doc = run_analysis(session.poses, session.frames, profile, opts)
            out[key] = {
                "analysis": canonical_sha256(doc),
                "stored": _stored(db, device_id, session, profile, opts),
            }
        db.engine.dispose()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", type=Path, help="compare with this earlier output")
    args = parser.parse_args()
    now = hashes()
    if args.check is None:
        json.dump(now, sys.stdout, indent=1)
        print()
        return 0
    before = json.loads(args.check.read_text())
    bad = [k for k in sorted(set(before) | set(now)) if before.get(k) != now.get(k)]
    for k in bad:
        print(f"DIFFERS {k}: {before.get(k)} -> {now.get(k)}")
    print(f"{len(now) - len(bad)} of {len(now)} sessions give identical documents")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
