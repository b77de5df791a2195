"""Every cell of the seed's Table I against the presets, with a reason for each cell the
presets do not reproduce within 0.8-1.25x.

The presets are physical models: white noise, scale errors that grow with the distance
from the isocentre, a translation error that grows with rotation and distance, and
rotation scale errors. Table I is one measurement per system, with position-specific
structure such a model cannot follow; forcing every cell would mean a lookup table, not a
tracker model. So the test holds the cells that match to 0.8-1.25x, and names the reason
for each one that does not (docs/method.md, "Table I cell by cell")."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.analysis import TrackingQA
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.transforms import AXES

#: Seed Table I, all rows (mm, deg): LR, SI, AP, pitch, roll, yaw; room lights on.
TABLE_I_FULL: dict[str, dict[str, list[float]]] = {
    "hd-surface-like": {
        "iso": [0.29, 0.37, 0.31, 0.03, 0.06, 0.07],
        "lr5": [0.31, 0.31, 0.45, 0.06, 0.07, 0.07],
        "lr10": [0.46, 0.49, 0.54, 0.06, 0.11, 0.07],
        "si5": [0.33, 0.45, 0.40, 0.05, 0.08, 0.07],
        "si10": [0.34, 0.52, 0.44, 0.04, 0.08, 0.07],
        "ap5": [0.37, 0.55, 0.32, 0.04, 0.09, 0.06],
        "ap10": [0.46, 0.60, 0.32, 0.04, 0.07, 0.08],
    },
    "legacy-surface-like": {
        "iso": [0.32, 0.20, 0.33, 0.21, 0.09, 0.04],
        "lr5": [0.69, 0.41, 0.45, 0.18, 0.13, 0.13],
        "lr10": [0.51, 0.62, 0.46, 0.22, 0.17, 0.18],
        "si5": [0.42, 0.31, 0.40, 0.21, 0.13, 0.12],
        "si10": [0.46, 0.51, 0.47, 0.28, 0.17, 0.16],
        "ap5": [0.48, 0.65, 0.39, 0.21, 0.19, 0.14],
        "ap10": [0.50, 0.74, 0.36, 0.23, 0.18, 0.15],
    },
    "polaris-like": {
        "iso": [0.03, 0.05, 0.04, 0.03, 0.02, 0.03],
        "lr5": [0.05, 0.05, 0.05, 0.03, 0.04, 0.04],
        "lr10": [0.13, 0.05, 0.06, 0.05, 0.05, 0.04],
        "si5": [0.12, 0.07, 0.06, 0.02, 0.03, 0.07],
        "si10": [0.18, 0.25, 0.07, 0.04, 0.04, 0.05],
        "ap5": [0.08, 0.05, 0.05, 0.02, 0.03, 0.07],
        "ap10": [0.09, 0.06, 0.06, 0.02, 0.03, 0.09],
    },
}

#: Why a cell is outside 0.8-1.25x.
LEVER = "lever"  # rotation scale error x lever arm inflates translations of rotated poses
POSITION = "position"  # the paper's value is specific to one position (an outlier row/col)
ROTATION = "rotation"  # the model's rotation errors do not depend on position; the paper's do
PATTERN = "pattern"  # the paper's growth with distance differs by axis and direction
REASONS = {
    LEVER: "the preset's rotation scale error, needed for the paper's maximal rotational "
    "RMSE, acts through the lever arm (30-150 mm) on every rotated pose's translation, "
    "also at the isocentre, where the paper shows noise only",
    POSITION: "a value specific to one position in the paper (e.g. Polaris LR 0.12-0.18 mm "
    "along SI but 0.05 mm along LR), which an error model smooth in the position cannot give",
    ROTATION: "the preset's rotation errors are per-axis scale errors, the same at every "
    "position; the paper's rotational RMSE varies by position (e.g. legacy yaw 0.04° at "
    "the isocentre, 0.12-0.18° elsewhere)",
    PATTERN: "the paper's translation error grows with the distance along some axes and "
    "not others (HD AP 0.54 mm at (±10,0,0) but 0.32 mm at (0,0,±10)), while a per-axis "
    "scale error grows along its own axis",
}
#: (preset, Table I group, axis) -> reason, for the fixed seeds 1, 2, 3.
EXCEPTIONS: dict[tuple[str, str, str], str] = {
    **{("hd-surface-like", g, a): r for g, a, r in [
        ("iso", "ap_mm", LEVER), ("iso", "pitch_deg", ROTATION), ("iso", "roll_deg", ROTATION),
        ("lr5", "si_mm", PATTERN), ("lr10", "ap_mm", PATTERN), ("lr10", "pitch_deg", ROTATION),
        ("lr10", "roll_deg", ROTATION), ("ap5", "ap_mm", PATTERN), ("ap10", "ap_mm", PATTERN),
    ]},
    **{("legacy-surface-like", g, a): r for g, a, r in [
        ("iso", "si_mm", LEVER), ("iso", "roll_deg", ROTATION), ("iso", "yaw_deg", ROTATION),
        ("lr5", "lr_mm", POSITION), ("lr5", "si_mm", PATTERN), ("lr5", "pitch_deg", ROTATION),
        ("lr10", "lr_mm", PATTERN), ("lr10", "si_mm", PATTERN), ("si5", "si_mm", PATTERN),
        ("si10", "si_mm", PATTERN), ("ap5", "si_mm", PATTERN), ("ap10", "si_mm", PATTERN),
        ("ap5", "lr_mm", PATTERN),
    ]},
    **{("polaris-like", g, a): r for g, a, r in [
        ("iso", "lr_mm", LEVER), ("iso", "si_mm", LEVER), ("iso", "ap_mm", LEVER),
        ("iso", "pitch_deg", ROTATION), ("iso", "roll_deg", ROTATION), ("iso", "yaw_deg", ROTATION),
        ("lr5", "lr_mm", LEVER), ("lr5", "si_mm", LEVER), ("lr5", "ap_mm", LEVER),
        ("lr5", "pitch_deg", ROTATION), ("lr5", "yaw_deg", ROTATION),
        ("lr10", "si_mm", LEVER), ("lr10", "yaw_deg", ROTATION),
        ("si5", "lr_mm", POSITION), ("si5", "si_mm", LEVER), ("si5", "pitch_deg", ROTATION),
        ("si5", "roll_deg", ROTATION),
        ("si10", "lr_mm", POSITION), ("si10", "yaw_deg", ROTATION),
        ("ap5", "si_mm", LEVER), ("ap5", "pitch_deg", ROTATION), ("ap5", "roll_deg", ROTATION),
        ("ap10", "si_mm", LEVER), ("ap10", "pitch_deg", ROTATION), ("ap10", "roll_deg", ROTATION),
    ]},
}  # fmt: skip


@pytest.fixture(scope="module")
def ratios() -> dict[tuple[str, str, str], float]:
    proto = get_protocol("paper-2016")
    out: dict[tuple[str, str, str], float] = {}
    for name, table in TABLE_I_FULL.items():
        acc: dict[str, list[list[float]]] = {}
        for seed in (1, 2, 3):
            s = simulate_session(proto, name, seed=seed)
            doc = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0).to_dict()
            for row in doc["evaluation"]["table_i"]:
                acc.setdefault(row["group"], []).append(
                    [np.nan if row["rmse"][a] is None else row["rmse"][a] for a in AXES]
                )
        for group, ref in table.items():
            mean = np.nanmean(np.array(acc[group], dtype=float), axis=0)
            for a, m, r in zip(AXES, mean, ref, strict=True):
                out[(name, group, a)] = float(m / r)
    return out


@pytest.mark.slow
def test_every_cell_is_within_0_8_to_1_25_or_has_a_reason(ratios):
    outside = {k for k, v in ratios.items() if not 0.8 <= v <= 1.25}
    unexplained = sorted(outside - set(EXCEPTIONS))
    assert not unexplained, [(k, round(ratios[k], 2)) for k in unexplained]
    assert all(r in REASONS for r in EXCEPTIONS.values())
    n_in = len(ratios) - len(outside)
    print(f"Table I: {n_in} of {len(ratios)} cells within 0.8-1.25x; {len(outside)} explained")
    # the exceptions are real: each listed cell is outside the band (no stale entries)
    stale = sorted(k for k in EXCEPTIONS if 0.8 <= ratios[k] <= 1.25)
    assert not stale, [(k, round(ratios[k], 2)) for k in stale]
