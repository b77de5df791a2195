"""Analysis throughput on a million-frame session, and the calibration's accuracy.

1. Analysing a 1,000,000-frame session (frames/s), against the time merely to parse its
   ``frames.csv``: the ratio says whether the analysis or the file reading dominates.
2. The calibration's ground-truth error for both methods over simulated sessions, next to
   the Cramér–Rao bound at the same noise (method notes, section 2).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from app.core.calibration import FrameNoise, calibrate, cramer_rao_bound, window_indices
from app.core.protocols import Protocol, get_protocol
from app.core.simulator import TRACKER_PRESETS, Extrinsics, TrackerPreset, simulate_session
from app.importers.csvfiles import (
    read_frames_csv,
    read_poses_csv,
    write_frames_csv,
    write_poses_csv,
)
from app.qa import TrackingQA

N_FRAMES = 1_000_000


def _million_frame_session():
    """paper-2016 at 60 frames/s with a dwell long enough for a million frames."""
    proto = get_protocol("paper-2016")
    preset = dataclasses.replace(TRACKER_PRESETS["polaris-like"], frame_rate_hz=60.0)
    per_pose_s = N_FRAMES / preset.frame_rate_hz / len(proto)
    dwell = per_pose_s - proto.settle_margin_s - 2.0
    long = Protocol(
        name="paper-2016-long", poses=proto.poses, dwell_s=round(dwell, 3), builtin=False
    )
    return simulate_session(long, preset, seed=1)


def throughput() -> None:
    t0 = time.perf_counter()
    s = _million_frame_session()
    t_sim = time.perf_counter() - t0
    n = len(s.frames)
    with tempfile.TemporaryDirectory(prefix="trackqa-bench-") as tmp:
        write_poses_csv(Path(tmp) / "poses.csv", s.poses)
        t0 = time.perf_counter()
        write_frames_csv(Path(tmp) / "frames.csv", s.frames)
        t_write = time.perf_counter() - t0
        size_mb = (Path(tmp) / "frames.csv").stat().st_size / 1e6
        t0 = time.perf_counter()
        poses = read_poses_csv(Path(tmp) / "poses.csv")
        frames = read_frames_csv(Path(tmp) / "frames.csv")
        t_parse = time.perf_counter() - t0
    results = {}
    for method in ("joint", "sequential"):
        t0 = time.perf_counter()
        res = TrackingQA(poses, frames).analyze(method=method)
        results[method] = time.perf_counter() - t0
    t_an = results["joint"]
    print(f"  session: {n:,} frames, {len(poses)} poses (simulated in {t_sim:.2f} s)")
    print(f"  write frames.csv ({size_mb:.0f} MB): {t_write:.2f} s")
    print(f"  parse frames.csv + poses.csv: {t_parse:.2f} s  ({n / t_parse:,.0f} frames/s)")
    print(f"  analyse (joint):      {t_an:.2f} s  ({n / t_an:,.0f} frames/s)")
    print(f"  analyse (sequential): {results['sequential']:.2f} s")
    print(f"  analysis / parse time ratio: {t_an / t_parse:.2f}")
    print(f"  verdict {res.verdict.status}, max RMSE {np.round(res.evaluation.max_rmse, 3)}")


def _noise_preset(kind: str, pos_mm: float, rot_deg: float, fps: float) -> TrackerPreset:
    return TrackerPreset(f"{kind}-noise", kind, fps, (pos_mm,) * 3, (rot_deg,) * 3)


def calibration_accuracy(n_seeds: int = 20) -> None:
    proto = get_protocol("paper-2016")
    cases = [
        ("IR noise 0.05 mm, 0.03 deg, 8 fps", _noise_preset("ir", 0.05, 0.03, 8.0), False),
        ("surface noise 0.3 mm, 0.06 deg, 4 fps", _noise_preset("surface", 0.3, 0.06, 4.0), False),
        ("polaris-like preset, phantom error", "polaris-like", True),
        ("hd-surface-like preset, phantom error", "hd-surface-like", True),
    ]
    print(f"  paper-2016 calibration (15 + 6 poses, ±3°, 15 s dwell), RMS over {n_seeds} seeds")
    print(f"  {'case':<40} {'method':<11} {'R_HA deg':>9} {'δ_HN mm':>8} {'better':>7}")
    for label, preset, phantom_error in cases:
        errs: dict[str, list[list[float]]] = {"sequential": [], "joint": []}
        bounds = []
        for seed in range(n_seeds):
            s = simulate_session(proto, preset, seed=1000 + seed, phantom_error=phantom_error)
            truth = Extrinsics.from_dict(s.truth["extrinsics"])
            for method in errs:
                c = calibrate(s.poses, s.frames, method=method)
                errs[method].append(
                    [
                        float(np.rad2deg((c.R_HA * truth.R_AH).magnitude())),
                        float(np.linalg.norm(c.delta_HN_mm - truth.delta_HN_mm)),
                    ]
                )
            if not phantom_error:
                lo, hi = window_indices(s.poses, s.frames)
                n = hi - lo
                pr = preset if isinstance(preset, TrackerPreset) else TRACKER_PRESETS[preset]
                noise = FrameNoise(
                    np.asarray(pr.position_noise_mm), np.asarray(pr.rotation_noise_deg)
                )
                bounds.append(
                    cramer_rao_bound(
                        s.poses.intended, s.poses.phase, n, noise, truth.R_HA,
                        truth.delta_AM_mm, truth.delta_HN_mm, truth.R_AM,
                    )
                )  # fmt: skip
        rms = {m: np.sqrt(np.mean(np.square(v), axis=0)) for m, v in errs.items()}
        wins = np.mean(np.array(errs["joint"])[:, 0] <= np.array(errs["sequential"])[:, 0])
        for method in ("sequential", "joint"):
            r = rms[method]
            extra = f"{wins:>6.0%}" if method == "joint" else ""
            print(f"  {label:<40} {method:<11} {r[0]:>9.4f} {r[1]:>8.3f} {extra:>7}")
        if bounds:
            b_R = np.mean([b["R_HA_deg"] for b in bounds])
            b_N = np.mean([b["delta_HN_mm"] for b in bounds])
            print(f"  {'':<40} {'CR bound':<11} {b_R:>9.4f} {b_N:>8.3f}")
    print("  (better: share of seeds where the joint R_HA error <= the sequential one)")


def run() -> None:
    throughput()
    calibration_accuracy()
