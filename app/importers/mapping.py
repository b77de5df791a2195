"""Per-device axis and sign mapping, from a device's own axes to the frame ``x, y, z`` stored.

Surface-imaging vendors do not publish their sign conventions, so each device gets a
mapping in its configuration, e.g. ``"x=-LAT,y=LNG,z=VRT"`` or ``{"x": "-LAT", ...}``.
The mapping is a signed permutation matrix ``M`` with ``p_out = M p_dev``; rotations are
mapped the same way, ``R_out = M R_dev Mᵀ``, so a frame's position and orientation stay
consistent.

A proper mapping (``det M = +1``) is itself a rotation, which the calibration absorbs
anyway. A mapping with ``det M = −1`` is a reflection: it changes the handedness of the
data and **no calibration can absorb it**. It is accepted (a device that reports in a
left-handed frame needs exactly that), but it is reported as a warning, because one wrong
sign is the usual cause.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

TARGET_AXES: tuple[str, ...] = ("x", "y", "z")


class MappingError(ValueError):
    """An axis mapping that is not a signed permutation of the device's axes."""


@dataclass(frozen=True)
class AxisMapping:
    """A validated mapping; ``matrix`` is ``M`` in ``p_out = M p_dev``."""

    matrix: NDArray[np.float64]
    source_axes: tuple[str, ...]
    spec: str

    @property
    def det(self) -> float:
        return float(np.linalg.det(self.matrix))

    @property
    def is_reflection(self) -> bool:
        return self.det < 0

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.matrix, np.eye(3)))

    @property
    def warning(self) -> str | None:
        """The reflection warning, or None for a proper mapping."""
        if not self.is_reflection:
            return None
        return (
            f"axis mapping {self.spec!r} has determinant -1: it is a reflection (a change of "
            "handedness) that calibration cannot absorb; check the signs unless the device "
            "really reports in a left-handed frame"
        )

    def apply_positions(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Map positions (n, 3) given in ``source_axes`` order."""
        return np.asarray(p, dtype=float) @ self.matrix.T

    def apply_rotations(self, r: Rotation) -> Rotation:
        """Map rotations expressed in the device axes: ``M R Mᵀ`` (proper even if det M < 0)."""
        if self.is_identity:
            return r
        mats = r.as_matrix()
        return Rotation.from_matrix(self.matrix @ mats @ self.matrix.T)


def identity_mapping(source_axes: tuple[str, ...]) -> AxisMapping:
    spec = ",".join(f"{t}={s}" for t, s in zip(TARGET_AXES, source_axes, strict=True))
    return AxisMapping(np.eye(3), tuple(source_axes), spec)


def parse_mapping(
    spec: str | dict[str, str] | AxisMapping | None, source_axes: tuple[str, ...]
) -> AxisMapping:
    """Validate a mapping against a device's three axis names (case-insensitive).

    ``None`` is the identity (``x`` = first source axis, and so on). Each of ``x, y, z``
    must be given exactly once, and each source axis used exactly once, with an optional
    ``+`` or ``-`` sign. Raises :class:`MappingError` naming the problem.
    """
    axes = tuple(a.upper() for a in source_axes)
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"a device needs three distinct axis names, got {source_axes!r}")
    if spec is None:
        return identity_mapping(axes)
    if isinstance(spec, AxisMapping):
        if tuple(a.upper() for a in spec.source_axes) != axes:
            raise MappingError(
                f"mapping {spec.spec!r} is for axes {', '.join(spec.source_axes)}, "
                f"not {', '.join(axes)}"
            )
        return spec
    if isinstance(spec, dict):
        items = [(str(k), str(v)) for k, v in spec.items()]
        text = ",".join(f"{k}={v}" for k, v in items)
    elif isinstance(spec, str):
        text = spec.strip()
        if not text:
            raise MappingError(
                f"axis mapping is empty; expected e.g. 'x=-{axes[0]},y={axes[1]},z={axes[2]}'"
            )
        items = []
        for part in text.split(","):
            if part.count("=") != 1:
                raise MappingError(
                    f"axis mapping {text!r}: {part.strip()!r} is not of the form 'x=AXIS' "
                    f"(pairs separated by commas, e.g. 'x=-{axes[0]},y={axes[1]},z={axes[2]}')"
                )
            k, v = part.split("=")
            items.append((k, v))
    else:
        raise MappingError(f"axis mapping must be a string or a dict, not {type(spec).__name__}")

    hint = f"each of x, y, z must map to one of {', '.join(axes)}, each used once, e.g. " + (
        f"'x=-{axes[0]},y={axes[1]},z={axes[2]}'"
    )
    matrix = np.zeros((3, 3))
    seen_target: dict[str, str] = {}
    used_source: dict[str, str] = {}
    for key, value in items:
        target = key.strip().lower()
        src = value.strip().upper()
        if target not in TARGET_AXES:
            raise MappingError(
                f"axis mapping {text!r}: unknown target axis {key.strip()!r}; {hint}"
            )
        if target in seen_target:
            raise MappingError(f"axis mapping {text!r}: {target} is given twice; {hint}")
        sign = 1.0
        if src and src[0] in "+-":
            sign = -1.0 if src[0] == "-" else 1.0
            src = src[1:].strip()
        if src not in axes:
            raise MappingError(
                f"axis mapping {text!r}: unknown device axis {value.strip()!r} for {target}; {hint}"
            )
        if src in used_source:
            raise MappingError(
                f"axis mapping {text!r}: {src} is used twice (for {used_source[src]} and "
                f"{target}); {hint}"
            )
        seen_target[target] = src
        used_source[src] = target
        matrix[TARGET_AXES.index(target), axes.index(src)] = sign
    missing = [t for t in TARGET_AXES if t not in seen_target]
    if missing:
        raise MappingError(f"axis mapping {text!r}: no source for {', '.join(missing)}; {hint}")
    return AxisMapping(matrix, axes, text)
