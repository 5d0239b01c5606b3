"""`calibration.json`: the calibration result that registration, localisation and capture read."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets.io import FormatError, as_float, as_pose, atomic_write_json, get, read_json
from ..datasets.session import CameraIntrinsics, now_iso

CALIBRATION_SCHEMA = "ugrt.calibration/1"
# A D435i's depth is within a few % of true; beyond these the depth images are in other units
# than session.json says, or are not the colour camera's depth.
DEPTH_SCALE_RANGE = (0.8, 1.2)
DEPTH_OFFSET_RANGE_M = (-0.05, 0.05)


@dataclass
class Calibration:
    mount: str                       # "eye-in-hand" or "eye-to-hand"
    method: str                      # "graph", "tsai", ...
    T_flange_cam: np.ndarray | None  # eye-in-hand
    cov_T_flange_cam: np.ndarray | None  # 6x6, tangent [rot, trans], camera (body) frame
    T_base_board: np.ndarray | None
    intrinsics: CameraIntrinsics
    depth_scale: float = 1.0
    depth_offset_m: float = 0.0
    T_base_cam: np.ndarray | None = None      # eye-to-hand
    cov_T_base_cam: np.ndarray | None = None
    rms_px: float = float("nan")
    per_station: list[dict[str, Any]] = field(default_factory=list)
    stations_used: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=now_iso)

    def to_json(self) -> dict:
        d: dict[str, Any] = {"schema": CALIBRATION_SCHEMA, "mount": self.mount, "method": self.method}
        if self.T_flange_cam is not None:
            d["T_flange_cam"] = self.T_flange_cam
            d["cov_T_flange_cam"] = self.cov_T_flange_cam
        if self.T_base_cam is not None:
            d["T_base_cam"] = self.T_base_cam
            d["cov_T_base_cam"] = self.cov_T_base_cam
        d.update({"T_base_board": self.T_base_board, "intrinsics": self.intrinsics.to_json(),
                  "depth": {"scale": self.depth_scale, "offset_m": self.depth_offset_m},
                  "residuals": {"rms_px": self.rms_px, "per_station": self.per_station},
                  "stations_used": self.stations_used, "created": self.created,
                  "ugrt_version": _version()})
        d.update(self.extra)
        return d


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("ugrt")
    except Exception:  # running from a source tree without an install
        return "0+unknown"


def write_calibration(path: Path | str, cal: Calibration) -> Path:
    return atomic_write_json(path, cal.to_json())


def _cov(value: Any, path: Path, field_name: str) -> np.ndarray | None:
    if value is None:
        return None
    try:
        C = np.asarray(value, dtype=float)
    except (TypeError, ValueError):   # a string, or rows of different lengths
        got = repr(value) if isinstance(value, str) else "rows of different lengths or non-numbers"
        raise FormatError(path, field_name, f"expected a 6x6 nested list of numbers, got {got}") from None
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        raise FormatError(path, field_name, f"expected a finite 6x6 covariance, got shape {C.shape}")
    if not np.allclose(C, C.T, atol=1e-12 + 1e-6 * np.abs(C).max()):
        raise FormatError(path, field_name, "covariance is not symmetric")
    # Positive definite, not only semi-definite: registration and localisation invert it (as a
    # noise model), and a singular one fails deep in GTSAM naming neither file nor field. The
    # tolerance is relative to the largest variance (radians^2 and metres^2 differ by orders).
    w = np.linalg.eigvalsh((C + C.T) / 2)
    if w.max() <= 0 or w.min() <= 1e-12 * w.max():
        raise FormatError(path, field_name, f"expected a positive definite covariance, got eigenvalues from "
                          f"{w.min():.3g} to {w.max():.3g} (singular or negative)")
    return C


def read_calibration(path: Path | str) -> Calibration:
    path = Path(path)
    d = read_json(path)
    if get(d, "schema", path) != CALIBRATION_SCHEMA:
        raise FormatError(path, "schema", f"expected {CALIBRATION_SCHEMA!r}, got {d.get('schema')!r}")
    mount = str(get(d, "mount", path))
    if mount == "eye-in-hand":
        T_fc = as_pose(get(d, "T_flange_cam", path), path, "T_flange_cam", max_translation_m=1.0)
        T_bc = None
    elif mount == "eye-to-hand":
        T_fc = None
        T_bc = as_pose(get(d, "T_base_cam", path), path, "T_base_cam")
    else:
        raise FormatError(path, "mount", f"expected 'eye-in-hand' or 'eye-to-hand', got {mount!r}")
    depth = d.get("depth", {}) or {}
    res = d.get("residuals", {}) or {}
    known = {"schema", "mount", "method", "T_flange_cam", "cov_T_flange_cam", "T_base_cam", "cov_T_base_cam",
             "T_base_board", "intrinsics", "depth", "residuals", "stations_used", "created", "ugrt_version"}
    return Calibration(
        mount=mount, method=str(d.get("method", "")),
        T_flange_cam=T_fc, cov_T_flange_cam=_cov(d.get("cov_T_flange_cam"), path, "cov_T_flange_cam"),
        T_base_board=None if d.get("T_base_board") is None else as_pose(d["T_base_board"], path, "T_base_board"),
        intrinsics=CameraIntrinsics.from_json(get(d, "intrinsics", path), path),
        depth_scale=as_float(depth.get("scale", 1.0), path, "depth.scale", lo=DEPTH_SCALE_RANGE[0], hi=DEPTH_SCALE_RANGE[1]),
        depth_offset_m=as_float(depth.get("offset_m", 0.0), path, "depth.offset_m", lo=DEPTH_OFFSET_RANGE_M[0],
                                  hi=DEPTH_OFFSET_RANGE_M[1]),
        T_base_cam=T_bc, cov_T_base_cam=_cov(d.get("cov_T_base_cam"), path, "cov_T_base_cam"),
        rms_px=float(res.get("rms_px", float("nan")) if res.get("rms_px") is not None else float("nan")),
        per_station=list(res.get("per_station", [])), stations_used=list(d.get("stations_used", [])),
        extra={k: v for k, v in d.items() if k not in known}, created=str(d.get("created", "")),
    )
