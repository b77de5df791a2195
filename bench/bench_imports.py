"""Import rates through a real server: multipart uploads and HTTP push, over real HTTP.

A ``trackqa serve`` process (one worker, a temporary SQLite database) receives:

* ``POST /api/v1/devices/{id}/imports``: a ``paper-2016`` recording of about 1M frames as
  ``frames.csv`` (``format=trackqa``) and as a PLUS ``.igs.mha`` (``format=plus``), with
  its ``poses.csv``. The request is the whole import: upload, parse, storage of the raw
  data, analysis and the answer. The server's first import (cold) is shown beside the
  warm ones.
* ``POST /api/v1/devices/{id}/frames``: the same frames as ``trackqa.push/1`` batches of
  10,000 frames, one keep-alive connection, spread over several devices (a device holds
  at most ``MAX_BUFFERED_FRAMES`` unread frames).

Each rate is printed in frames/s beside the server's CPU seconds, and as a ratio against a
baseline measured in the same run, in this process: the parse of the same file (or of the
same batches) alone. The issue's goal is ≥ 300k frames/s for both. Nothing is asserted.

Then where a multipart import's server CPU goes, measured in this process on the same
files: the parse, the encoding of the raw blocks (``rawcodec``, most of the storage's
CPU: its zlib pass) and the analysis the import runs (``TrackingQA.analyze``).
``TRACKQA_BENCH_IMPORT_FRAMES`` sets the size (default 1,000,000).
"""

from __future__ import annotations

import http.client
import json
import os
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

N_FRAMES = int(os.environ.get("TRACKQA_BENCH_IMPORT_FRAMES", "1000000"))
PUSH_BATCH = 10_000
GOAL_FRAMES_PER_S = 300_000


def _seed(url: str, n_devices: int) -> tuple[str, list[int]]:
    from app.api.tokens import issue_token
    from app.storage.engine import Database
    from app.storage.migrations import init_db
    from app.storage.models import Device, User

    init_db(url)
    db = Database(url)
    try:
        with db.transaction() as s:
            user = User(name="bench-imports", role="admin", active=True)
            s.add(user)
            devices = [
                Device(name=f"push {k}", kind="ir", tracker_source="push:")
                for k in range(n_devices)
            ]
            s.add_all(devices)
            s.flush()
            secret, _ = issue_token(s, user)
            return secret, [d.id for d in devices]
    finally:
        db.dispose()


def _multipart(fields: dict[str, str], files: dict[str, tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts: list[bytes] = []
    for k, v in fields.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
        )
    for k, (filename, data) in files.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"; '
            f'filename="{filename}"\r\nContent-Type: application/octet-stream\r\n\r\n'.encode()
        )
        parts.append(data)
        parts.append(b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def _post(
    conn: http.client.HTTPConnection, path: str, token: str, body: bytes, ctype: str
) -> tuple[int, bytes]:
    conn.request(
        "POST",
        path,
        body=body,
        headers={"Authorization": f"Bearer {token}", "Content-Type": ctype},
    )
    r = conn.getresponse()
    return r.status, r.read()


def _push_bodies(frames: Any) -> list[bytes]:
    """The frames as ``trackqa.push/1`` batches (encoded before the clock starts)."""
    import numpy as np
    import orjson

    cols = {
        "t_s": frames.t_s,
        "x_mm": frames.position_mm[:, 0],
        "y_mm": frames.position_mm[:, 1],
        "z_mm": frames.position_mm[:, 2],
        "qw": frames.quat_wxyz[:, 0],
        "qx": frames.quat_wxyz[:, 1],
        "qy": frames.quat_wxyz[:, 2],
        "qz": frames.quat_wxyz[:, 3],
    }
    valid = frames.valid
    bodies = []
    for s in range(0, len(frames), PUSH_BATCH):
        sl = slice(s, s + PUSH_BATCH)
        part = {k: np.asarray(v[sl]).tolist() for k, v in cols.items()}
        batch = []
        for j, good in enumerate(valid[sl].tolist()):
            f: dict[str, Any] = {"valid": 1 if good else 0}
            for k, values in part.items():
                v = values[j]
                f[k] = v if v == v else None  # an invalid frame's NaN is JSON null
            batch.append(f)
        bodies.append(orjson.dumps({"schema": "trackqa.push/1", "frames": batch}))
    return bodies


def run() -> None:
    import sys

    from app.hardware.trackers.push import MAX_BUFFERED_FRAMES
    from bench.bench_analysis import _plus_file, _session
    from bench.bench_load import REPO, _cpu_s, _server

    sys.path.insert(0, str(REPO))
    from app.importers import import_frames
    from app.importers.csvfiles import parse_frames_csv_file, write_frames_csv, write_poses_csv
    from app.importers.push import parse_push_batch

    sim = _session(N_FRAMES)
    n = len(sim.frames)
    per_device = max(PUSH_BATCH, MAX_BUFFERED_FRAMES // PUSH_BATCH * PUSH_BATCH)
    n_push_devices = -(-n // per_device)
    with tempfile.TemporaryDirectory(prefix="trackqa-bench-imports-") as d:
        tmp = Path(d)
        write_poses_csv(tmp / "poses.csv", sim.poses)
        write_frames_csv(tmp / "frames.csv", sim.frames)
        _plus_file(sim.frames, tmp / "recording.igs.mha")
        poses_raw = (tmp / "poses.csv").read_bytes()
        token, device_ids = _seed(f"sqlite:///{tmp / 'imports.db'}", 1 + n_push_devices)
        bodies = _push_bodies(sim.frames)

        # baselines, in this process: the parse of the same bytes alone
        base: dict[str, float] = {}
        t0 = time.perf_counter()
        with (tmp / "frames.csv").open("rb") as f:
            parse_frames_csv_file(f, name="frames.csv")
        base["trackqa"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        import_frames("plus", tmp / "recording.igs.mha")
        base["plus"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for b in bodies:
            parse_push_batch(b)
        base["push"] = time.perf_counter() - t0

        print(f"  {n:,} frames, one server process (SQLite), real HTTP on 127.0.0.1")
        print("  baseline: the parse of the same file / batches alone, in the bench process")
        print(f"  goal: ≥ {GOAL_FRAMES_PER_S:,} frames/s")
        print(f"  {'request':<26} {'MiB':>6} {'wall s':>7} {'server CPU s':>13} "
              f"{'frames/s':>10} {'/goal':>6} {'parse s':>8} {'ratio':>6}")  # fmt: skip
        with _server(f"sqlite:///{tmp / 'imports.db'}", 1, tmp) as (host, port, pgid):
            conn = http.client.HTTPConnection(host, port, timeout=600)
            rows: list[tuple[str, float, float, float, float]] = []
            # The server's first import also pays for its lazy imports and for faulting in
            # its memory for the first time (seconds here): cold, beside the warm ones.
            imports = (
                ("trackqa", "frames.csv", "cold"),
                ("trackqa", "frames.csv", "warm"),
                ("plus", "recording.igs.mha", "warm"),
            )
            for fmt, fname, when in imports:
                data = (tmp / fname).read_bytes()
                body, ctype = _multipart(
                    {"format": fmt, "profile": "srs"},
                    {"poses": ("poses.csv", poses_raw), "frames": (fname, data)},
                )
                cpu0 = _cpu_s(pgid, None)
                t0 = time.perf_counter()
                status, answer = _post(
                    conn, f"/api/v1/devices/{device_ids[0]}/imports", token, body, ctype
                )
                wall = time.perf_counter() - t0
                cpu = _cpu_s(pgid, None) - cpu0
                if status != 201:
                    print(f"  multipart {fmt:<12} failed: {status} {answer[:300]!r}")
                    continue
                what = f"multipart {fmt} ({when})"
                rows.append((what, len(data) / 2**20, wall, cpu, base[fmt]))
            push_bytes = sum(len(b) for b in bodies)
            cpu0 = _cpu_s(pgid, None)
            t0 = time.perf_counter()
            failed = None
            for k, b in enumerate(bodies):
                device = device_ids[1 + k * PUSH_BATCH // per_device]
                status, answer = _post(
                    conn, f"/api/v1/devices/{device}/frames", token, b, "application/json"
                )
                if status != 202:
                    failed = f"batch {k}: {status} {answer[:300]!r}"
                    break
            wall = time.perf_counter() - t0
            cpu = _cpu_s(pgid, None) - cpu0
            conn.close()
            if failed:
                print(f"  push failed: {failed}")
            else:
                rows.append(("push (10k/batch, warm)", push_bytes / 2**20, wall, cpu, base["push"]))
        for what, mib, wall, cpu, parse in rows:
            rate = n / wall
            goal = rate / GOAL_FRAMES_PER_S
            print(f"  {what:<26} {mib:>6.0f} {wall:>7.2f} {cpu:>13.2f} {rate:>10,.0f} "
                  f"{goal:>6.2f} {parse:>8.2f} {wall / parse:>6.2f}")  # fmt: skip
        print(json.dumps({"n_frames": n, "push_devices": n_push_devices}))
        _split(tmp)


def _split(tmp: Path) -> None:
    """CPU seconds of an import's parts, in this process (see the module docstring)."""
    from app.importers import import_frames
    from app.importers.csvfiles import parse_frames_csv_file, parse_poses_csv
    from app.qa import TrackingQA
    from app.storage.rawcodec import encode_frames
    from app.storage.repository.raw import split_frames, take_frames

    poses = parse_poses_csv((tmp / "poses.csv").read_bytes(), name="poses.csv")

    def trackqa() -> Any:
        with (tmp / "frames.csv").open("rb") as f:
            return parse_frames_csv_file(f, name="frames.csv")

    def plus() -> Any:
        with (tmp / "recording.igs.mha").open("rb") as f:
            return import_frames("plus", f, name="recording.igs.mha").frames

    print("  server CPU of an import, by part (CPU s, in this process)")
    print(f"  {'format':<10} {'parse':>7} {'encode':>7} {'analyse':>8} {'sum':>6} {'frames/s':>10}")
    for fmt, parse in (("trackqa", trackqa), ("plus", plus)):
        c0 = time.process_time()
        frames = parse()
        c1 = time.process_time()
        for sl in split_frames(poses, frames):
            encode_frames(take_frames(frames, sl))
        c2 = time.process_time()
        TrackingQA(poses, frames).analyze(profile="srs", method="joint")
        c3 = time.process_time()
        print(f"  {fmt:<10} {c1 - c0:>7.2f} {c2 - c1:>7.2f} {c3 - c2:>8.2f} {c3 - c0:>6.2f} "
              f"{len(frames) / (c3 - c0):>10,.0f}")  # fmt: skip
