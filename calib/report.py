"""Outputs besides calibration.json: a ROS-style YAML, a per-station residual PNG, a method table."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..datasets.io import atomic_write_bytes, atomic_write_with
from ..robot.transforms import T_to_quat_xyzw
from .result import Calibration


def ros_yaml_text(cal: Calibration) -> str:
    """`parent`/`child` frames with translation + quaternion [x, y, z, w], as a static transform publisher takes."""
    import yaml
    if cal.mount == "eye-in-hand":
        T, parent, child, cov = cal.T_flange_cam, "flange", "camera_color_optical_frame", cal.cov_T_flange_cam
    else:
        T, parent, child, cov = cal.T_base_cam, "base", "camera_color_optical_frame", cal.cov_T_base_cam
    q, t = T_to_quat_xyzw(T)
    d = {"header": {"frame_id": parent}, "child_frame_id": child, "mount": cal.mount, "method": cal.method,
         "transform": {"translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
                       "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}},
         "rms_px": float(cal.rms_px)}
    if cov is not None:
        d["covariance_tangent_rot_trans"] = {"frame": "child (body)", "data": [float(v) for v in np.asarray(cov).ravel()]}
    return yaml.safe_dump(d, sort_keys=False)


def write_ros_yaml(path: Path | str, cal: Calibration) -> Path:
    return atomic_write_bytes(path, ros_yaml_text(cal).encode())


def write_residual_png(path: Path | str, cal: Calibration) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = cal.per_station
    ids = [str(r["id"]) for r in rows]
    has_depth = any("depth_rms_m" in r for r in rows)
    has_arm = any("arm_test" in r for r in rows)
    n = 1 + has_depth + has_arm
    fig, axes = plt.subplots(n, 1, figsize=(max(6, 0.3 * len(ids) + 2), 1 + 2 * n), squeeze=False)
    ax = axes[0, 0]
    ax.bar(ids, [r.get("rms_px", np.nan) for r in rows], color="tab:blue")
    ax.axhline(cal.rms_px, color="k", lw=0.8, ls="--", label=f"overall {cal.rms_px:.3f} px")
    ax.set_ylabel("corner RMS (px)")
    ax.set_title(f"calibration residuals per station ({cal.method}, {cal.mount})")
    ax.legend(loc="upper right")
    if has_depth:
        axes[1, 0].bar(ids, [1e3 * r.get("depth_rms_m", np.nan) for r in rows], color="tab:orange")
        axes[1, 0].set_ylabel("depth-to-board RMS (mm)")
    if has_arm:
        # the arm reading against the image (calib/station_check.py): above 1 is named in a warning
        ratio = [r["arm_test"]["statistic"] / r["arm_test"]["limit"] if "arm_test" in r else np.nan for r in rows]
        axes[-1, 0].bar(ids, ratio, color=["tab:red" if v > 1 else "tab:gray" for v in ratio])
        axes[-1, 0].axhline(1.0, color="k", lw=0.8, ls="--")
        axes[-1, 0].set_ylabel("arm test / limit")
    axes[-1, 0].set_xlabel("station")
    fig.tight_layout()
    out = atomic_write_with(path, lambda p: fig.savefig(p, dpi=100))
    plt.close(fig)
    return out


def method_table(rows) -> list[list[str]]:
    """Rows for a printed table: method, RMS px, difference from the graph (deg, mm)."""
    out = []
    for r in rows:
        if r.T_hand_eye is None:
            out.append([r.method, "failed", "", "", r.error[:40]])
            continue
        out.append([r.method, f"{r.rms_px:.4f}", f"{r.d_rot_deg:.4f}" if np.isfinite(r.d_rot_deg) else "",
                    f"{r.d_trans_mm:.3f}" if np.isfinite(r.d_trans_mm) else "", ""])
    return out
