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

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.transforms import AXES
from app.qa import TrackingQA
from tests.paper import TABLE_I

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
    for name, table in TABLE_I.items():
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
