"""Forward kinematics and the geometric Jacobian of the Realman RM65 arms.

Modified (Craig) DH: the transform from link i-1 to link i is
    Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i + offset_i) Tz(d_i).
`ArmModel.dh` is the one definition of the arm; the casadi model in `ugrt.robot.symbolic`
is built from the same table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .transforms import inv_T, make_T


@dataclass(frozen=True)
class DHRow:
    a_prev_m: float
    alpha_prev_rad: float
    d_m: float
    offset_rad: float


@dataclass(frozen=True)
class ArmModel:
    name: str
    dh: tuple[DHRow, ...]
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_speed_rad_s: np.ndarray
    repeatability_m: float = 0.05e-3
    reach_m: float = 0.610

    @property
    def dof(self) -> int:
        return len(self.dh)

    def within_limits(self, q: np.ndarray, margin_rad: float = 0.0) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return np.all((q >= self.lower_rad + margin_rad) & (q <= self.upper_rad - margin_rad), axis=-1)

    def random_configurations(self, n: int, rng: np.random.Generator, margin_rad: float = 0.0) -> np.ndarray:
        return rng.uniform(self.lower_rad + margin_rad, self.upper_rad - margin_rad, size=(n, self.dof))


def _rm65(name: str, d6_m: float) -> ArmModel:
    deg = np.pi / 180.0
    table = [
        (0.0, 0.0, 0.2405, 0.0),
        (0.0, 90.0, 0.0, 90.0),
        (0.256, 0.0, 0.0, 90.0),
        (0.0, 90.0, 0.210, 0.0),
        (0.0, -90.0, 0.0, 0.0),
        (0.0, 90.0, d6_m, 0.0),
    ]
    limits = np.array([178.0, 130.0, 135.0, 178.0, 128.0, 360.0]) * deg
    speeds = np.array([180.0, 180.0, 225.0, 225.0, 225.0, 225.0]) * deg
    return ArmModel(
        name=name,
        dh=tuple(DHRow(a, al * deg, d, off * deg) for a, al, d, off in table),
        lower_rad=-limits,
        upper_rad=limits,
        max_speed_rad_s=speeds,
    )


RM65_6F = _rm65("RM65-6F", 0.1725)
RM65_B = _rm65("RM65-B", 0.144)
MODELS = {m.name: m for m in (RM65_6F, RM65_B)}


def arm_model(name: str) -> ArmModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown arm model {name!r}; expected one of {sorted(MODELS)}") from None


def _link_transform(row: DHRow, theta: np.ndarray) -> np.ndarray:
    """(N,4,4) transform from link i-1 to link i for joint angles theta (N,)."""
    ca, sa = np.cos(row.alpha_prev_rad), np.sin(row.alpha_prev_rad)
    th = theta + row.offset_rad
    ct, st = np.cos(th), np.sin(th)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 3] = ct, -st, row.a_prev_m
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st * ca, ct * ca, -sa, -sa * row.d_m
    T[..., 2, 0], T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = st * sa, ct * sa, ca, ca * row.d_m
    T[..., 3, 3] = 1.0
    return T


@lru_cache(maxsize=16)
def _dh_columns(dh: tuple[DHRow, ...]) -> tuple[np.ndarray, ...]:
    """The per-row constants of `_link_transform` as arrays over the rows (same arithmetic)."""
    ca = np.array([np.cos(r.alpha_prev_rad) for r in dh])
    sa = np.array([np.sin(r.alpha_prev_rad) for r in dh])
    return (ca, sa, np.array([r.offset_rad for r in dh]), np.array([r.a_prev_m for r in dh]),
            np.array([-np.sin(r.alpha_prev_rad) * r.d_m for r in dh]),
            np.array([np.cos(r.alpha_prev_rad) * r.d_m for r in dh]))


def link_frames(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """`T_base_link_i` for i = 0..6 (link 0 is the base), shape (N,7,4,4) or (7,4,4)."""
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    # Every row's `_link_transform` at once (numpy call overhead dominates for a few q).
    ca, sa, off, a, msd, cd = _dh_columns(model.dh)
    th = q + off
    ct, st = np.cos(th), np.sin(th)
    L = np.zeros(q.shape + (4, 4))
    L[..., 0, 0], L[..., 0, 1], L[..., 0, 3] = ct, -st, a
    L[..., 1, 0], L[..., 1, 1], L[..., 1, 2], L[..., 1, 3] = st * ca, ct * ca, -sa, msd
    L[..., 2, 0], L[..., 2, 1], L[..., 2, 2], L[..., 2, 3] = st * sa, ct * sa, ca, cd
    L[..., 3, 3] = 1.0
    frames = np.empty((q.shape[0], model.dof + 1, 4, 4))
    frames[:, 0] = np.eye(4)
    for i in range(model.dof):
        frames[:, i + 1] = frames[:, i] @ L[:, i]
    return frames[0] if single else frames


def fk(model: ArmModel, q: np.ndarray, T_flange_tool: np.ndarray | None = None) -> np.ndarray:
    """`T_base_flange` (or `T_base_tool`) for joint angles q, (6,) -> (4,4) or (N,6) -> (N,4,4)."""
    T = link_frames(model, q)[..., -1, :, :]
    if T_flange_tool is not None:
        T = T @ np.asarray(T_flange_tool, dtype=float)
    return T


def jacobian(model: ArmModel, q: np.ndarray, T_flange_tool: np.ndarray | None = None) -> np.ndarray:
    """Geometric Jacobian in the base frame, rows [v (3); w (3)] of the tool point.

    (6,) -> (6,6) or (N,6) -> (N,6,6). Every joint is revolute about its link's z axis.
    """
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    frames = link_frames(model, np.atleast_2d(q))
    T_end = frames[:, -1]
    if T_flange_tool is not None:
        T_end = T_end @ np.asarray(T_flange_tool, dtype=float)
    p_end = T_end[:, :3, 3]
    z = frames[:, 1:, :3, 2]  # (N,6,3)
    p = frames[:, 1:, :3, 3]
    J = np.empty((q.reshape(-1, model.dof).shape[0], 6, model.dof))
    J[:, :3, :] = np.swapaxes(np.cross(z, p_end[:, None, :] - p), 1, 2)
    J[:, 3:, :] = np.swapaxes(z, 1, 2)
    return J[0] if single else J


@dataclass(frozen=True)
class Tool:
    """A rigid tool on the flange: probe tip (+z into the body) or camera optical frame."""

    name: str
    T_flange_tool: np.ndarray = field(default_factory=lambda: np.eye(4))

    def T_base_tool(self, model: ArmModel, q: np.ndarray) -> np.ndarray:
        return fk(model, q, self.T_flange_tool)

    def T_base_flange_for(self, T_base_tool: np.ndarray) -> np.ndarray:
        return np.asarray(T_base_tool, dtype=float) @ inv_T(self.T_flange_tool)


def default_probe_tool(length_m: float = 0.16) -> Tool:
    """Probe tip `length_m` out along the flange z axis (a straight linear-array holder)."""
    return Tool("probe", make_T(np.eye(3), [0.0, 0.0, length_m]))
