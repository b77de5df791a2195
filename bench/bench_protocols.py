"""Shorter protocols with the same confidence: adaptive dwell, and a calibration designed
from the Cramér–Rao bound. Virtual time on the simulator; every figure is a ratio against a
baseline measured in the same run.

1. ``paper-2016-adaptive`` against ``paper-2016`` (15 s dwells), each through the real
   runner (driver + phantom simulator over a socket + sim tracker, ``SimClock``), at IR
   (polaris-like) and surface (hd-surface-like) noise: the session time ratio, and the
   ratio of the evaluation errors' standard uncertainty (the analysis's ``u_error``, which
   the verdict's intervals use: frame noise, calibration and phantom scatter), and of its
   frame-noise part alone.
2. ``paper-2016-crb`` against the seed's calibration: predicted (Cramér–Rao) and Monte
   Carlo (100 seeds) uncertainty of ``δ_HN`` and ``R_HA``, at the issue's surface noise
   (0.3 mm, 0.06°, 4 fps) and IR noise (0.05 mm, 0.03°, 8 fps), and the calibration time.
"""

from __future__ import annotations

import numpy as np

from app.core.clock import SimClock
from app.core.design import predict_protocol
from app.core.protocols import Protocol, get_protocol
from app.core.transforms import AXES
from app.hardware.phantom import open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker
from app.qa import TrackingQA
from tests.monte_carlo import IR, SURFACE, calibration_only, monte_carlo

SEEDS_RUN = (11, 12)
SEEDS_MC = range(100)


def _run(protocol: Protocol, preset: str, seed: int) -> tuple[float, np.ndarray, np.ndarray]:
    """(session s, median u_error per axis, median frame-noise SE per axis) of one run."""
    clock = SimClock()
    phantom = open_phantom(f"sim://?seed={seed}", clock=clock)
    try:
        tracker = open_tracker(f"sim:{preset}", phantom=phantom, clock=clock, seed=seed)
        res = TrajectoryRunner(phantom, tracker, protocol, clock=clock).run()
    finally:
        phantom.close()
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    ev = [p for p in doc["evaluation"]["poses"] if p["tracked"]]
    u = np.median([[p["u_error"][a] for a in AXES] for p in ev], axis=0)
    se = np.median([[p["sd"][a] / np.sqrt(p["n_frames"]) for a in AXES] for p in ev], axis=0)
    return res.ended_s - res.started_s, u, se


def _adaptive() -> None:
    fixed, adaptive = get_protocol("paper-2016"), get_protocol("paper-2016-adaptive")
    print("   adaptive dwell vs paper-2016 (15 s), virtual time, runner + simulators:")
    print(
        "   tracker            fixed min  adaptive min  time ratio  u_error ratio  frame-SE ratio"
    )
    for preset in ("polaris-like", "hd-surface-like"):
        tf, ta, uf, ua, sf, sa = [], [], [], [], [], []
        for seed in SEEDS_RUN:
            t, u, s = _run(fixed, preset, seed)
            tf.append(t), uf.append(u), sf.append(s)
            t, u, s = _run(adaptive, preset, seed)
            ta.append(t), ua.append(u), sa.append(s)
        u_ratio = np.mean(ua, axis=0) / np.mean(uf, axis=0)
        s_ratio = np.mean(sa, axis=0) / np.mean(sf, axis=0)
        print(
            f"   {preset:<18} {np.mean(tf) / 60:9.1f}  {np.mean(ta) / 60:12.1f}  "
            f"{np.mean(ta) / np.mean(tf):10.3f}  {np.median(u_ratio):8.3f} "
            f"(max {u_ratio.max():.3f})  {np.median(s_ratio):8.3f}"
        )
    print("   (u_error: median over tracked evaluation poses per axis, the ratio's median and")
    print("    worst over the six axes; goal at IR noise: time ratio <= 1/3 at equal u_error)")


def _designed() -> None:
    seed, crb = calibration_only("paper-2016"), calibration_only("paper-2016-crb")
    print("   calibration designed from the Cramér–Rao bound vs the seed's 15 + 6 poses:")
    print("   noise    protocol         δ_HN pred  δ_HN MC  MC/pred   R_HA pred  R_HA MC  cal. min")
    for label, preset in (("surface", SURFACE), ("IR", IR)):
        out = {}
        for p in (seed, crb):
            pred = predict_protocol(p, preset)
            mc = monte_carlo(p, preset, SEEDS_MC)
            out[p.name] = (pred, mc)
            hn_p, hn_m = pred.calibration["delta_HN_mm"], mc["delta_HN_mm"]
            print(
                f"   {label:<8} {p.name:<16} {hn_p:8.3f}  {hn_m:7.3f}  {hn_m / hn_p:7.3f}"
                f"   {pred.calibration['R_HA_deg']:8.4f}  {mc['R_HA_deg']:7.4f}  "
                f"{pred.time_s['total'] / 60:8.2f}"
            )
        (ps, ms), (pc, mcc) = out[seed.name], out[crb.name]
        r_pred = pc.calibration["delta_HN_mm"] / ps.calibration["delta_HN_mm"]
        print(
            f"   {label:<8} ratio crb/seed:  δ_HN predicted {r_pred:.3f}, "
            f"Monte Carlo {mcc['delta_HN_mm'] / ms['delta_HN_mm']:.3f}; "
            f"time {pc.time_s['total'] / ps.time_s['total']:.3f}"
        )


def run() -> None:
    _adaptive()
    _designed()
