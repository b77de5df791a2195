"""Memory benchmark: peak RSS of a real ``trackqa serve`` process per import and per export.

A server process is started on a temporary SQLite database; its resident memory is read
from ``/proc/PID/status`` (``VmRSS``, and the peak ``VmHWM``, which is reset through
``/proc/PID/clear_refs`` before each scenario). A ``frames.csv`` of about 200,000 frames is
built from a simulated daily-quick session (resampled densely, so the analysis still
passes), then:

* one import, and 4 imports in parallel (``POST /devices/{id}/imports``);
* one export, and 4 exports in parallel (``GET /sessions/{id}/frames.csv``);
* 8 anonymous 20 MB uploads: how long until each 401, and how much body was sent.

Figures are ratios in this run: the peak growth over the server's RSS just before the
scenario, divided by the file size (per client for the parallel cases). Streaming keeps
the export's about flat in the number of clients. ``TRACKQA_BENCH_SERVER_PYTHONPATH``
runs another checkout's server (to compare with an older version).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

N_FRAMES = 200_000
N_PARALLEL = 4


def _rss_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/{pid}/status")


def _reset_peak(pid: int) -> bool:
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _recording(out: Path) -> tuple[bytes, bytes]:
    """poses.csv and a dense frames.csv (about N_FRAMES frames) that analyse cleanly."""
    from scipy.spatial.transform import Rotation, Slerp

    from app.core.data import FrameSet
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session
    from app.importers.csvfiles import frames_csv_text, poses_csv_text

    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=3)
    f = sim.frames
    keep = f.valid & np.isfinite(f.position_mm).all(axis=1)
    t0, p0, q0 = f.t_s[keep], f.position_mm[keep], f.quat_wxyz[keep]
    t = np.linspace(t0[0], t0[-1], N_FRAMES)
    pos = np.column_stack([np.interp(t, t0, p0[:, k]) for k in range(3)])
    rot = Slerp(t0, Rotation.from_quat(q0[:, [1, 2, 3, 0]], scalar_first=False))(t)
    quat = rot.as_quat()[:, [3, 0, 1, 2]]
    dense = FrameSet(t_s=t, position_mm=pos, quat_wxyz=quat, valid=np.ones(len(t), bool))
    poses = poses_csv_text(sim.poses).encode()
    frames = frames_csv_text(dense).encode()
    (out / "poses.csv").write_bytes(poses)
    (out / "frames.csv").write_bytes(frames)
    return poses, frames


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: ``trackqa`` as this interpreter runs it (PYTHONPATH may point at another checkout).
TRACKQA = [
    sys.executable,
    "-c",
    "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))",
]


def _start(tmp: Path) -> tuple[subprocess.Popen[bytes], str, str]:
    db_url = f"sqlite:///{tmp / 'bench.db'}"
    port = _free_port()
    env = {**os.environ, "TRACKQA_SIM_SPEED": "inf"}
    env.pop("TRACKQA_DATABASE_URL", None)
    other = os.environ.get("TRACKQA_BENCH_SERVER_PYTHONPATH")
    if other:
        env["PYTHONPATH"] = other
    out = subprocess.run([*TRACKQA, "user", "add", "bench", "--role",
                          "admin", "--db", db_url], capture_output=True, text=True, env=env,
                         cwd=tmp)  # fmt: skip
    lines = out.stdout.strip().splitlines()
    token = lines[-1].strip() if lines else ""
    if not token.startswith("tqa_"):
        raise RuntimeError(f"no token issued: {out.stdout} {out.stderr}")
    log = (tmp / "serve.log").open("wb")
    proc = subprocess.Popen(
        [*TRACKQA, "serve", "--port", str(port), "--db", db_url],
        env=env, cwd=tmp, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            with urllib.request.urlopen(f"{base}/api/v1/health", timeout=1):
                break
        except OSError:
            time.sleep(0.1)
    return proc, base, token


def _parallel(n: int, fn: Any) -> list[Any]:
    results: list[Any] = [None] * n

    def one(i: int) -> None:
        results[i] = fn(i)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return results


def _peak(pid: int, base_kib: int, fn: Any) -> tuple[float, Any]:
    """Peak RSS growth (MiB) while ``fn`` runs, over the RSS just before it (memory an
    earlier scenario left allocated is not counted again)."""
    time.sleep(0.5)
    before = _rss_kib(pid, "VmRSS")
    _reset_peak(pid)
    result = fn()
    return (_rss_kib(pid, "VmHWM") - before) / 1024.0, result


def _anonymous_upload(base: str, size: int) -> tuple[float, int, str]:
    host, port = base.removeprefix("http://").split(":")
    head = (
        "POST /api/v1/devices/1/imports HTTP/1.1\r\nHost: x\r\n"
        "Content-Type: multipart/form-data; boundary=B\r\n"
        f"Content-Length: {size}\r\n\r\n"
    ).encode()
    chunk = b"x" * 65536
    sent = 0
    with socket.create_connection((host, int(port)), timeout=30) as s:
        t0 = time.monotonic()
        s.sendall(head)
        s.setblocking(False)
        answer = b""
        while sent < size and not answer:
            try:
                answer = s.recv(4096)
            except BlockingIOError:
                try:
                    sent += s.send(chunk)
                except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                    time.sleep(0.001)
        s.setblocking(True)
        if not answer:
            answer = s.recv(4096)
        took = time.monotonic() - t0
    return took, sent, answer.split(b"\r\n", 1)[0].decode(errors="replace")


def run() -> None:
    import httpx

    with tempfile.TemporaryDirectory(prefix="trackqa-bench-mem-") as d:
        tmp = Path(d)
        poses, frames = _recording(tmp)
        size_mib = len(frames) / 2**20
        proc, base, token = _start(tmp)
        try:
            pid = proc.pid
            auth = {"Authorization": f"Bearer {token}"}
            client = httpx.Client(base_url=base, headers=auth, timeout=600)
            dev = client.post("/api/v1/devices", json={"name": "bench-mem", "kind": "ir"})
            dev_id = dev.json()["id"]
            time.sleep(1.0)
            base_kib = _rss_kib(pid, "VmRSS")
            print(f"   frames.csv {size_mib:.1f} MiB ({N_FRAMES} frames); "
                  f"idle server RSS {base_kib / 1024:.0f} MiB")  # fmt: skip

            def upload(_: int = 0) -> int:
                files = {"poses": ("poses.csv", poses), "frames": ("frames.csv", frames)}
                with httpx.Client(base_url=base, headers=auth, timeout=600) as c:
                    r = c.post(f"/api/v1/devices/{dev_id}/imports", files=files)
                if r.status_code != 201:
                    raise RuntimeError(f"import: {r.status_code} {r.text[:300]}")
                return int(r.json()["id"])

            def export(sid: int) -> int:
                n = 0
                with (
                    httpx.Client(base_url=base, headers=auth, timeout=600) as c,
                    c.stream("GET", f"/api/v1/sessions/{sid}/frames.csv") as r,
                ):
                    for piece in r.iter_raw():
                        n += len(piece)
                return n

            grow, sid = _peak(pid, base_kib, upload)
            print(f"   import x1: peak +{grow:.0f} MiB = {grow / size_mib:.2f} x file size")
            grow, _ = _peak(pid, base_kib, lambda: _parallel(N_PARALLEL, upload))
            print(f"   import x{N_PARALLEL} in parallel: peak +{grow:.0f} MiB = "
                  f"{grow / size_mib / N_PARALLEL:.2f} x file size per client")  # fmt: skip
            grow, n = _peak(pid, base_kib, lambda: export(sid))
            print(f"   export x1 ({n / 2**20:.1f} MiB): peak +{grow:.0f} MiB = "
                  f"{grow / size_mib:.2f} x file size")  # fmt: skip
            t0 = time.perf_counter()
            grow, _ = _peak(pid, base_kib, lambda: _parallel(N_PARALLEL, lambda i: export(sid)))
            took = time.perf_counter() - t0
            per_client = grow / size_mib / N_PARALLEL
            print(f"   export x{N_PARALLEL} in parallel: peak +{grow:.0f} MiB = "
                  f"{per_client:.2f} x file size per client, {took:.1f} s")  # fmt: skip
            anon = _parallel(8, lambda i: _anonymous_upload(base, 20 * 2**20))
            worst_s = max(a[0] for a in anon)
            most = max(a[1] for a in anon) / 2**20
            statuses = sorted({a[2] for a in anon})
            print(f"   anonymous 20 MiB upload x8: {', '.join(statuses)} after at most "
                  f"{worst_s:.2f} s, at most {most:.1f} MiB of body sent")  # fmt: skip
            client.close()
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    run()
