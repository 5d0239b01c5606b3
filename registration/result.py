"""`registration.json`: what `ugrt register` writes and localisation reads (DESIGN.md contract)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..calib.result import _cov, _version
from ..datasets.io import FormatError, as_float, as_pose, atomic_write_json, check_cov_frame, cov_frame, get, read_json
from ..datasets.session import now_iso

REGISTRATION_SCHEMA = "ugrt.registration/1"
COV_FRAME = cov_frame("T_base_ct", "ct")   # the joint graph's marginal of T_base_ct
HAND_EYE_COV_FRAME = cov_frame("T_flange_cam", "cam")   # and of the hand-eye it refined


@dataclass
class RegistrationRecord:
    T_base_ct: np.ndarray
    cov_T_base_ct: np.ndarray
    T_flange_cam: np.ndarray
    fitness: float
    rmse_m: float
    overlap: float
    converged: bool
    timing_s: dict[str, float]
    cov_T_flange_cam: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    failure: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=now_iso)

    def to_json(self) -> dict:
        d = {"schema": REGISTRATION_SCHEMA, "T_base_ct": self.T_base_ct, "cov_T_base_ct": self.cov_T_base_ct,
             "cov_frame": COV_FRAME,
             "T_flange_cam": self.T_flange_cam, "cov_T_flange_cam": self.cov_T_flange_cam,
             **({"cov_T_flange_cam_frame": HAND_EYE_COV_FRAME} if self.cov_T_flange_cam is not None else {}),
             "fitness": self.fitness, "rmse_m": self.rmse_m, "overlap": self.overlap, "converged": self.converged,
             "failure": self.failure, "timing_s": self.timing_s, "warnings": self.warnings,
             "created": self.created, "ugrt_version": _version()}
        d.update(self.extra)
        return d


def _unmeasured(value) -> np.ndarray:
    """A failed registration's covariance: NaN where the file holds null."""
    try:
        C = np.array(value, dtype=float)
    except (TypeError, ValueError):
        C = np.zeros(0)
    return C if C.shape == (6, 6) else np.full((6, 6), np.nan)


def write_registration(path: Path | str, rec: RegistrationRecord) -> Path:
    return atomic_write_json(path, rec.to_json())


def read_registration(path: Path | str) -> RegistrationRecord:
    path = Path(path)
    d = read_json(path)
    if get(d, "schema", path) != REGISTRATION_SCHEMA:
        raise FormatError(path, "schema", f"expected {REGISTRATION_SCHEMA!r}, got {d.get('schema')!r}")
    conv = get(d, "converged", path)
    if not isinstance(conv, bool):
        raise FormatError(path, "converged", f"expected true or false, got {conv!r}")
    # a registration that failed is written whole, with what it could not measure as null
    cov = _cov(get(d, "cov_T_base_ct", path), path, "cov_T_base_ct") if conv else _unmeasured(d.get("cov_T_base_ct"))
    check_cov_frame(d, path, COV_FRAME)
    check_cov_frame(d, path, HAND_EYE_COV_FRAME, "cov_T_flange_cam_frame")
    timing = d.get("timing_s", {}) or {}
    if not isinstance(timing, dict):
        raise FormatError(path, "timing_s", "expected an object of stage -> seconds")
    known = {"schema", "T_base_ct", "cov_T_base_ct", "cov_frame", "T_flange_cam", "cov_T_flange_cam",
             "cov_T_flange_cam_frame", "fitness",
             "rmse_m", "overlap", "converged", "failure", "timing_s", "warnings", "created", "ugrt_version"}
    def score(key: str, hi: float | None) -> float:
        v = get(d, key, path)
        return float("nan") if v is None and not conv else as_float(v, path, key, lo=0.0, hi=hi)

    return RegistrationRecord(
        T_base_ct=as_pose(get(d, "T_base_ct", path), path, "T_base_ct"), cov_T_base_ct=cov,
        T_flange_cam=as_pose(get(d, "T_flange_cam", path), path, "T_flange_cam", 1.0),
        fitness=score("fitness", 1.0), rmse_m=score("rmse_m", None), overlap=score("overlap", 1.0),
        converged=conv, timing_s={str(k): float(v) for k, v in timing.items()},
        cov_T_flange_cam=_cov(d.get("cov_T_flange_cam"), path, "cov_T_flange_cam") if conv else
        _unmeasured(d.get("cov_T_flange_cam")),
        warnings=[str(w) for w in d.get("warnings", [])], failure=str(d.get("failure", "")),
        extra={k: v for k, v in d.items() if k not in known}, created=str(d.get("created", "")))
