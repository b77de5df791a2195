"""Analysis against the floor of reading the file, and the importers against their parse.

What a user waits for is a whole process, so everything here runs ``trackqa`` as a fresh
child process and compares it with a baseline child measured in the same run:

1. ``trackqa analyze --json`` on a 1M-frame session, against a fresh Python that imports
   numpy and scipy's ``Rotation`` and runs ``numpy.loadtxt`` on the same ``frames.csv``:
   the cold first run beside the median of warm runs, and peak RSS against the file size.
2. The stages of that analysis, in one child process (seconds and share).
3. Linearity: the analysis/read ratio, CPU seconds per million frames and peak RSS from
   10k to 5M frames.
4. ``import_frames`` for ``--format plus`` and ``--format csv`` on about 1M frames, against
   the fastest parse of the same file (Arrow's CSV reader tokenising it), in wall and in
   CPU seconds, and peak RSS against the file size. The same imports through a real
   server over HTTP, and HTTP push, are in ``bench_imports``.

Figures are ratios; nothing is asserted.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
N_MAIN = 1_000_000
LINEAR_SIZES = (10_000, 100_000, 500_000, 1_000_000, 2_000_000, 5_000_000)
WARM_RUNS = 2

# Each child reports its own peak RSS (VmHWM) at exit: the rusage of a child also counts
# the pages it shared with this (large) parent before exec.
HWM = (
    "import atexit, sys; atexit.register(lambda: sys.stderr.write('VmHWM ' + next("
    "l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')) + chr(10)))"
)
BASELINE = (
    f"{HWM}; import numpy, scipy.spatial.transform; "
    "numpy.loadtxt(sys.argv[1], delimiter=',', skiprows=1)"
)
CLI = f"{HWM}; from app.cli import main; sys.argv[0] = 'trackqa'; sys.exit(main())"


def _child(code: str, *args: str) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds, peak RSS MiB) of ``python -c code args``, a fresh process.

    CPU time (user + system) is printed beside the wall time: on a shared machine it is
    the steadier of the two."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise RuntimeError(f"child failed ({proc.returncode}): {err[-500:]}")
    hwm = [ln.split()[1] for ln in err.splitlines() if ln.startswith("VmHWM ")]
    return wall, usage.ru_utime + usage.ru_stime, int(hwm[-1]) / 1024


def _session(n_frames: int):
    """paper-2016 at 60 frames/s with dwells long enough for about ``n_frames`` frames
    (at 120 frames/s beyond 2M frames, where 60 would need dwells over the 600 s a
    protocol allows)."""
    from app.core.protocols import Protocol, get_protocol
    from app.core.simulator import TRACKER_PRESETS, simulate_session

    proto = get_protocol("paper-2016")
    rate_hz = 60.0 if n_frames <= 2_000_000 else 120.0
    preset = dataclasses.replace(TRACKER_PRESETS["polaris-like"], frame_rate_hz=rate_hz)
    per_pose_s = n_frames / preset.frame_rate_hz / len(proto)
    dwell = max(per_pose_s - proto.settle_margin_s - 2.0, 1.0)
    long = Protocol(
        name="paper-2016-long", poses=proto.poses, dwell_s=round(dwell, 3), builtin=False
    )
    return simulate_session(long, preset, seed=1)


def _write_session(n_frames: int, out: Path) -> tuple[Path, Path, int]:
    from app.importers.csvfiles import write_frames_csv, write_poses_csv

    s = _session(n_frames)
    out.mkdir(parents=True, exist_ok=True)
    write_poses_csv(out / "poses.csv", s.poses)
    write_frames_csv(out / "frames.csv", s.frames)
    return out / "poses.csv", out / "frames.csv", len(s.frames)


def _pair(poses: Path, frames: Path, runs: int) -> dict[str, list[tuple[float, float, float]]]:
    """Interleaved runs of the baseline and the CLI, the first of each being cold."""
    out: dict[str, list[tuple[float, float]]] = {"read": [], "analyze": []}
    for _ in range(runs):
        out["read"].append(_child(BASELINE, str(frames)))
        out["analyze"].append(_child(CLI, "analyze", str(poses), str(frames), "--json"))
    return out


STAGES = r"""
import json, sys, time
t = {}
def clocks(): return time.perf_counter(), time.process_time()
w0, c0 = clocks()
from app.cli import build_parser, freed_memory_kept_for_reuse, fresh_memory_without_hugepage_advice
import app.cli.analysis  # what the console script imports and sets before any work
fresh_memory_without_hugepage_advice()
freed_memory_kept_for_reuse()
build_parser()
w1, c1 = clocks()
t["imports at start-up"] = (w1 - w0, c1 - c0)
from pathlib import Path
from typing import Any
from app.core import calibration, evaluation, timing
from app.qa import TrackingQA
from app.importers.csvfiles import read_frames_csv, read_poses_csv
from app.records import document_sha256
def stage(name, fn):
    w, c = clocks(); r = fn(); w1, c1 = clocks(); t[name] = (w1 - w, c1 - c); return r
poses = stage("read poses.csv", lambda: read_poses_csv(Path(sys.argv[1])))
frames = stage("read frames.csv (Arrow) + frame rules", lambda: read_frames_csv(Path(sys.argv[2])))
qa = TrackingQA(poses, frames)
stage("analysis input checks", lambda: qa._check(frames))
stage("clock offset estimate", lambda: timing.estimate_time_offset(poses, frames))
motion = stage("dwell motion", lambda: timing.dwell_motion(poses, frames))
cal = stage("calibration (joint)", lambda: calibration.calibrate(poses, frames, method="joint"))
stage("evaluation", lambda: evaluation.evaluate(poses, frames, cal))
res = stage("the whole analyze()", lambda: TrackingQA(poses, frames).analyze())
def doc():
    from app.contracts.result import ResultDocument
    d = ResultDocument.model_validate(res.to_dict()).to_dict()
    d["content_sha256"] = document_sha256(d)
    return json.dumps(d, indent=2, allow_nan=False)
stage("result document + JSON", doc)
t["peak RSS MiB"] = next(  # VmHWM: ru_maxrss would count the parent's pages before exec
    int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM")
) / 1024
print(json.dumps(t))
"""


def _stages(poses: Path, frames: Path) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", STAGES, str(poses), str(frames)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def analysis_vs_read(tmp: Path) -> None:
    poses, frames, n = _write_session(N_MAIN, tmp / "main")
    size_mib = frames.stat().st_size / 2**20
    runs = _pair(poses, frames, 1 + WARM_RUNS)
    print(f"  session: {n:,} frames, frames.csv {size_mib:.0f} MiB")
    print("  baseline: fresh python, import numpy + scipy Rotation, numpy.loadtxt(frames.csv)")
    print(f"  {'':<22} {'base wall':>9} {'wall':>7} {'ratio':>6} {'base CPU':>9} {'CPU':>7} "
          f"{'ratio':>6}")  # fmt: skip
    cases = (("cold (first run)", slice(0, 1)), (f"warm (median of {WARM_RUNS})", slice(1, None)))
    for label, sel in cases:
        r = [statistics.median(x[k] for x in runs["read"][sel]) for k in (0, 1)]
        a = [statistics.median(x[k] for x in runs["analyze"][sel]) for k in (0, 1)]
        print(f"  {label:<22} {r[0]:>9.2f} {a[0]:>7.2f} {a[0] / r[0]:>6.2f} {r[1]:>9.2f} "
              f"{a[1]:>7.2f} {a[1] / r[1]:>6.2f}")  # fmt: skip
    rss_a = max(x[2] for x in runs["analyze"])
    rss_r = max(x[2] for x in runs["read"])
    warm_a = statistics.median(x[0] for x in runs["analyze"][1:])
    print(f"  peak RSS: analyze {rss_a:.0f} MiB = {rss_a / size_mib:.2f}x the file "
          f"(baseline {rss_r:.0f} MiB = {rss_r / size_mib:.2f}x)")  # fmt: skip
    print(f"  frames/s, whole process (warm): {n / warm_a:,.0f}")
    st = _stages(poses, frames)
    rss = st.pop("peak RSS MiB")
    whole = st.pop("the whole analyze()")
    base = statistics.median(x[1] for x in runs["read"][1:])
    print("  stages (one child process; the analyze() parts run again inside it, warm;")
    print("  'x base' = the stage's CPU over the warm baseline's whole-process CPU):")
    print(f"    {'stage':<40} {'wall s':>7} {'CPU s':>7} {'x base':>7}")
    for name, (wall, cpu) in st.items():
        print(f"    {name:<40} {wall:>7.3f} {cpu:>7.3f} {cpu / base:>7.2f}")
    print(f"    {'the whole analyze()':<40} {whole[0]:>7.3f} {whole[1]:>7.3f} "
          f"{whole[1] / base:>7.2f}")  # fmt: skip
    print(f"    {'peak RSS of the stage run':<40} {rss:>7.0f} MiB = {rss / size_mib:.2f}x the file")


def linearity(tmp: Path) -> None:
    print("  linearity (warm, median of 2; ratios = analyze / baseline in the same run):")
    print(f"  {'frames':>10} {'base CPU s':>10} {'CPU s':>7} {'ratio':>6} {'CPU s/M':>8} "
          f"{'wall ratio':>10} {'RSS MiB':>8} {'RSS/file':>8}")  # fmt: skip
    for size in LINEAR_SIZES:
        poses, frames, n = _write_session(size, tmp / f"lin{size}")
        _pair(poses, frames, 1)  # warm the page cache
        runs = _pair(poses, frames, 2)
        r = [statistics.median(x[k] for x in runs["read"]) for k in (0, 1)]
        a = [statistics.median(x[k] for x in runs["analyze"]) for k in (0, 1)]
        rss = max(x[2] for x in runs["analyze"])
        size_mib = frames.stat().st_size / 2**20
        print(f"  {n:>10,} {r[1]:>10.2f} {a[1]:>7.2f} {a[1] / r[1]:>6.2f} {a[1] / n * 1e6:>8.2f} "
              f"{a[0] / r[0]:>10.2f} {rss:>8.0f} {rss / size_mib:>8.2f}")  # fmt: skip
        for p in (poses, frames):
            p.unlink()


PLUS_HEAD = (
    "ObjectType = Image\nNDims = 3\nAnatomicalOrientation = RAI\nBinaryData = True\n"
    "CompressedData = False\nDimSize = 1 1 {n}\nElementSpacing = 1 1 1\nOffset = 0 0 0\n"
    "TransformMatrix = 1 0 0 0 1 0 0 0 1\nElementType = MET_UCHAR\n"
    "DefaultFrameTransformName = ToolToTracker\nUltrasoundImageOrientation = MF\n"
)


def _plus_file(frames, out: Path) -> None:
    """A PLUS sequence metafile of ``frames`` (the old header style, one transform)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    n = len(frames)
    q = np.where(np.isfinite(frames.quat_wxyz), frames.quat_wxyz, [1.0, 0, 0, 0])
    m = np.zeros((n, 4, 4))
    m[:, :3, :3] = Rotation.from_quat(q, scalar_first=True).as_matrix()
    m[:, :3, 3] = np.nan_to_num(frames.position_mm)
    m[:, 3, 3] = 1.0
    with out.open("w") as f:
        f.write(PLUS_HEAD.format(n=n))
        step = 50_000
        for s in range(0, n, step):
            rows = []
            for i in range(s, min(n, s + step)):
                mat = " ".join(f"{v:.9g}" for v in m[i].ravel())
                status = "OK" if frames.valid[i] else "INVALID"
                rows.append(
                    f"Seq_Frame{i:04d}_FrameNumber = {i}\n"
                    f"Seq_Frame{i:04d}_ToolToTrackerTransform = {mat}\n"
                    f"Seq_Frame{i:04d}_ToolToTrackerTransformStatus = {status}\n"
                    f"Seq_Frame{i:04d}_Timestamp = {frames.t_s[i]:.6f}\n"
                )
            f.write("".join(rows))
        f.write("ElementDataFile = LOCAL\n")


IMPORT = r"""
import sys, time
from pathlib import Path
from typing import Any
kind, path = sys.argv[1], sys.argv[2]
import pyarrow as pa, pyarrow.csv as pc
from app.importers import import_frames
import app.importers.generic, app.importers.plus
def rss_mib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
before = rss_mib()
t0 = time.perf_counter()  # the parse itself, after the imports
c0 = time.process_time()
if kind.startswith("parse"):
    sep = "=" if path.endswith(".mha") else ","
    pool = pa.system_memory_pool() if kind == "parse-system" else pa.default_memory_pool()
    pc.read_csv(
        path,
        memory_pool=pool,
        read_options=pc.ReadOptions(use_threads=False, autogenerate_column_names=True),
        parse_options=pc.ParseOptions(
            delimiter=sep, quote_char=False, invalid_row_handler=lambda r: "skip"
        ),
        convert_options=pc.ConvertOptions(
            column_types={"f0": pa.string(), "f1": pa.string()} if sep == "=" else None
        ),
    )
else:
    cols = "t=t_s,x=x_mm,y=y_mm,z=z_mm,qw=qw,qx=qx,qy=qy,qz=qz,valid=valid"
    kw = {"columns": cols} if kind == "csv" else {}
    r = import_frames(kind, Path(path), **kw)
# VmHWM, not ru_maxrss: after exec, ru_maxrss still counts the (large) parent's pages
peak = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM"))
peak /= 1024
print(time.perf_counter() - t0, peak, peak - before, time.process_time() - c0)
"""


def _import_child(kind: str, path: Path) -> tuple[float, float, float, float]:
    """(wall s, peak RSS MiB, RSS growth MiB, CPU s) of one import (or parse) child."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", IMPORT, kind, str(path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-600:])
    sec, rss, grown, cpu = out.stdout.split()
    return float(sec), float(rss), float(grown), float(cpu)


def importers(tmp: Path) -> None:
    from app.importers.csvfiles import write_frames_csv

    s = _session(N_MAIN)
    csv_path = tmp / "frames.csv"
    write_frames_csv(csv_path, s.frames)
    plus_path = tmp / "recording.igs.mha"
    _plus_file(s.frames, plus_path)
    n = len(s.frames)
    print(f"  import_frames on {n:,} frames (time after the imports; peak RSS of the child)")
    print("  baseline: Arrow's CSV reader tokenising the same file (',' or '=' fields),")
    print("  the faster of its default memory pool and the system allocator")
    print("  RSS/file: peak RSS of the import child / file size; growth/file: its growth over")
    print("  the RSS after the imports (the interpreter, numpy, scipy, Arrow) / file size")
    print("  CPU ratio: the same with CPU seconds (steadier than wall time on a shared machine)")
    print(f"  {'format':<8} {'MiB':>6} {'parse s':>8} {'import s':>9} {'ratio':>6} "
          f"{'CPU ratio':>10} {'frames/s':>11} {'RSS/file':>9} {'growth/file':>12}")  # fmt: skip
    for kind, path in (("csv", csv_path), ("plus", plus_path)):
        size = path.stat().st_size / 2**20
        try:
            # the fastest parse: Arrow's default memory pool and the system allocator
            # (which the importers use), each twice
            parses = [_import_child(p, path) for p in ("parse", "parse-system") * 2]
            runs = [_import_child(kind, path) for _ in range(2)]
        except RuntimeError as exc:
            print(f"  {kind:<8} failed: {exc}")
            continue
        base = min(r[0] for r in parses)
        base_cpu = min(r[3] for r in parses)
        cpu = min(r[3] for r in runs)
        sec = min(r[0] for r in runs)
        rss = max(r[1] for r in runs)
        grown = max(r[2] for r in runs)
        print(f"  {kind:<8} {size:>6.0f} {base:>8.2f} {sec:>9.2f} {sec / base:>6.2f} "
              f"{cpu / base_cpu:>10.2f} {n / sec:>11,.0f} {rss / size:>9.2f} "
              f"{grown / size:>12.2f}")  # fmt: skip


def run() -> None:
    with tempfile.TemporaryDirectory(prefix="trackqa-bench-analysis-") as d:
        tmp = Path(d)
        analysis_vs_read(tmp)
        linearity(tmp)
        importers(tmp)
