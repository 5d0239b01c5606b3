"""Covariances as people read them: sigmas in mm and degrees per named axis, and strong correlations.

GTSAM's Pose3 tangent is [rotation, translation] in the body frame (right perturbation), so the
sigmas of `T_flange_cam` are about the camera's own axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PoseSigmas:
    name: str          # e.g. "T_flange_cam"
    frame: str         # the frame the axes belong to (the body frame of the pose)
    rot_deg: np.ndarray  # (3,) about x, y, z
    trans_mm: np.ndarray  # (3,) along x, y, z

    def to_json(self) -> dict:
        return {"pose": self.name, "frame": self.frame, "rot_deg": self.rot_deg.tolist(), "trans_mm": self.trans_mm.tolist()}

    def __str__(self) -> str:
        r = ", ".join(f"{v:.4f}" for v in self.rot_deg)
        t = ", ".join(f"{v:.4f}" for v in self.trans_mm)
        return f"{self.name} (axes of {self.frame}): rot sigma [{r}] deg, trans sigma [{t}] mm"


def pose_sigmas(name: str, frame: str, cov6: np.ndarray) -> PoseSigmas:
    sd = np.sqrt(np.clip(np.diag(cov6), 0, None))
    return PoseSigmas(name, frame, np.rad2deg(sd[:3]), sd[3:] * 1e3)


def correlations(cov: np.ndarray) -> np.ndarray:
    sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    return cov / np.outer(sd, sd)


def strong_correlations(cov: np.ndarray, names: list[str], threshold: float = 0.8) -> list[tuple[str, str, float]]:
    """Pairs of parameters with |correlation| above threshold: the stations did not vary enough to separate them.

    A pose's own rotation and translation (names "P.r?" and "P.t?") are skipped: in the body-frame
    tangent they always correlate through the lever arm to the board, whatever the stations.
    """
    C = correlations(cov)
    out = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            pi, pj = names[i].rsplit(".", 1), names[j].rsplit(".", 1)
            if pi[0] == pj[0] and pi[1][0] != pj[1][0]:
                continue
            if abs(C[i, j]) > threshold:
                out.append((names[i], names[j], float(C[i, j])))
    return out


def pose_param_names(pose: str) -> list[str]:
    return [f"{pose}.r{a}" for a in "xyz"] + [f"{pose}.t{a}" for a in "xyz"]


def ellipsoid_mahalanobis2(cov6: np.ndarray, xi6: np.ndarray) -> float:
    """Squared Mahalanobis distance of a tangent error; inside the 95 % ellipsoid when < chi2(6) 12.59."""
    return float(xi6 @ np.linalg.solve(cov6, xi6))
