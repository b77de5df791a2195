"""Figures of the seed paper (Belcher et al., Med. Phys. 43 (2016)) that the tests hold
the simulator presets and whole acquisitions to, transcribed once."""

from __future__ import annotations

#: Table I, every row: the RMSE of each group of evaluation poses (mm, deg) in the order of
#: ``app.core.transforms.AXES`` (LR, SI, AP, pitch, roll, yaw), room lights on, per system
#: under the name of the simulator preset modelled on it.
TABLE_I: dict[str, dict[str, list[float]]] = {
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

#: Table I's maximal RMSE per system (method notes, section 3): the worst group on each axis.
TABLE_I_MAX: dict[str, tuple[float, ...]] = {
    system: tuple(max(column) for column in zip(*rows.values(), strict=True))
    for system, rows in TABLE_I.items()
}
