"""Forward kinematics in casadi, built from the same `ArmModel.dh` table as the numpy FK.

One definition of the arm: `kinematics.ArmModel.dh` (modified DH, Rx(alpha) Tx(a) Rz(theta+offset)
Tz(d)). The casadi expressions feed the IK's constraints and their exact derivatives.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .kinematics import ArmModel, DHRow


def _link_transform(row: DHRow, theta) -> ca.SX:
    ca_, sa = float(np.cos(row.alpha_prev_rad)), float(np.sin(row.alpha_prev_rad))
    # Exact zeros/ones for the common 0 and +-90 deg twists keep the expressions short.
    ca_, sa = (round(ca_) if abs(ca_ - round(ca_)) < 1e-15 else ca_), (round(sa) if abs(sa - round(sa)) < 1e-15 else sa)
    th = theta + row.offset_rad
    c, s = ca.cos(th), ca.sin(th)
    return ca.vertcat(
        ca.horzcat(c, -s, 0, row.a_prev_m),
        ca.horzcat(s * ca_, c * ca_, -sa, -sa * row.d_m),
        ca.horzcat(s * sa, c * sa, ca_, ca_ * row.d_m),
        ca.horzcat(0, 0, 0, 1),
    )


def link_frames_sx(model: ArmModel, q) -> list:
    """`T_base_link_i` for i = 0..dof as casadi 4x4 expressions of q (SX or MX, length dof)."""
    frames = [ca.DM.eye(4)]
    for i, row in enumerate(model.dh):
        frames.append(frames[-1] @ _link_transform(row, q[i]))
    return frames


def fk_sx(model: ArmModel, q, T_flange_tool: np.ndarray | None = None):
    T = link_frames_sx(model, q)[-1]
    if T_flange_tool is not None:
        T = T @ ca.DM(np.asarray(T_flange_tool, dtype=float))
    return T


def fk_function(model: ArmModel, T_flange_tool: np.ndarray | None = None) -> ca.Function:
    """casadi Function q (dof) -> T_base_tool (4x4); handy for tests and numeric use."""
    q = ca.SX.sym("q", model.dof)
    return ca.Function("fk", [q], [fk_sx(model, q, T_flange_tool)], ["q"], ["T"])
