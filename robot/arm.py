"""The small interface every arm driver implements, and the state it reports.

Drivers (official Realman SDK, and later others) live in their own modules; the capture and
motion code only ever sees this protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import UgrtError


class ArmError(UgrtError):
    """A driver or controller failure (refused command, lost connection, timeout, motion cut short).

    Drivers raise it only after they have asked the arm to stop.
    """


@dataclass
class ArmState:
    joints_rad: np.ndarray      # (6,)
    T_base_flange: np.ndarray   # as the controller reports it (its FK of the measured joints)
    error_codes: list[int]


@runtime_checkable
class Arm(Protocol):
    model_name: str

    def state(self) -> ArmState: ...

    def move_joints(self, q_rad: np.ndarray, speed_frac: float, block: bool = True) -> None:
        """Joint-space move; raises a UgrtError subclass (after stopping the arm) on any driver error."""

    def move_linear(self, T_base_tool: np.ndarray, speed_frac: float, block: bool = True) -> None:
        """Straight-line Cartesian move of the active tool frame."""

    def set_tool(self, name: str, T_flange_tool: np.ndarray, payload_kg: float = 0.0) -> None: ...

    def stop(self) -> None:
        """Stop at once (rm_set_arm_stop); must be safe to call at any time, twice."""

    def close(self) -> None: ...
