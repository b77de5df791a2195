"""The ``Phantom`` interface every motion-phantom driver implements, and its errors.

A vendor driver (HexaMotion, QUASAR, a lab's Arduino rig) is one new module with a class
that satisfies :class:`Phantom`; the trajectory runner and the service only see this.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.core.kinematics import KinematicsError
from app.core.kinematics import PhantomLimitError as KinematicLimitError

__all__ = [
    "FAULT_CODES",
    "KinematicsError",
    "Phantom",
    "PhantomDisconnected",
    "PhantomError",
    "PhantomFault",
    "PhantomLimitError",
    "PhantomStatus",
    "PhantomTimeout",
]

#: Fault codes reported as ``STATUS FAULT <code>`` (docs/serial-protocol.md).
FAULT_CODES: dict[int, str] = {
    1: "stopped (latched by STOP until RESET)",
    2: "stall (following error: a strut could not reach its target)",
    3: "limit switch hit",
    4: "drive fault (amplifier over-current or over-temperature)",
    5: "encoder fault",
}


class PhantomError(Exception):
    """Any failure talking to or moving the phantom."""


class PhantomFault(PhantomError):  # noqa: N818 (names in the interface)
    """The phantom reports a fault; it stays latched until ``reset()``."""

    def __init__(self, code: int, message: str | None = None) -> None:
        self.code = code
        text = FAULT_CODES.get(code, "unknown fault")
        super().__init__(message or f"phantom fault {code}: {text}")


class PhantomLimitError(KinematicLimitError, PhantomError):
    """A pose outside the phantom's reach; nothing was sent.

    Both the ``ValueError`` of :func:`app.core.kinematics.check_reachable` and a
    :class:`PhantomError`, so either ``except`` catches it.
    """

    @classmethod
    def wrap(cls, exc: KinematicLimitError) -> PhantomLimitError:
        return cls(str(exc), pose_index=exc.pose_index, pose_id=exc.pose_id, strut=exc.strut)


class PhantomTimeout(PhantomError):  # noqa: N818 (names in the interface)
    """No (valid) reply in time, or the phantom did not settle in time."""


class PhantomDisconnected(PhantomError):  # noqa: N818 (names in the interface)
    """The port went away (cable pulled, socket closed, device reset)."""


@dataclass(frozen=True)
class PhantomStatus:
    state: str  # "idle" | "moving" | "fault"
    fault_code: int = 0

    @property
    def idle(self) -> bool:
        return self.state == "idle"

    @property
    def moving(self) -> bool:
        return self.state == "moving"

    @property
    def fault(self) -> bool:
        return self.state == "fault"

    def __str__(self) -> str:
        return f"fault {self.fault_code}" if self.fault else self.state


@runtime_checkable
class Phantom(Protocol):
    def identify(self) -> str: ...

    def check_reachable(
        self, poses6: ArrayLike, pose_ids: tuple[str, ...] | list[str] | None = None
    ) -> None: ...

    def move_to(self, pose6: ArrayLike) -> None: ...

    def status(self) -> PhantomStatus: ...

    def wait_settled(self, timeout_s: float) -> NDArray[np.float64]: ...

    def achieved_pose(self) -> NDArray[np.float64]: ...

    def home(self) -> None: ...

    def stop(self) -> None: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...
