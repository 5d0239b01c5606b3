"""Does one station stand out: an arm reading its image disagrees with, or a station the result rests on.

A station whose flange pose was read at the wrong moment (the arm not yet settled, the reading of
the station before) still looks fine in its image: its corners fit, because the station's flange
pose is an unknown of the graph and takes up the error. The error shows in that pose's correction
from the reading, and it can pull the hand-eye. A plain chi2 of the correction would miss it: the
flange priors' variance factor is estimated from all stations, and one bad reading inflates it.

So each station's correction v (the reading to the solved flange pose, in its tangent) is tested
against its own covariance P - Sigma (P the prior, Sigma the posterior: Baarda's data snooping,
in its multivariate form), in the directions the image checks (whitened redundancy above 0.05):
    w = v^T (P - Sigma)^+ v,
divided by a variance factor taken from the median station, not from all, so the outlier cannot
hide itself. A station is flagged when w exceeds chi2's (1 - alpha / G) quantile: with alpha 1 %,
a set that fits the model raises a false alarm once in a hundred calibrations. bench/calib.py:
joint 6 of one station read 0.1 deg off is named in 20 of 20 d435i runs (20 x that arm's noise)
and 10 of 20 hard ones (5 x), and none of the 40 clean runs raised an alarm.

Apart from that test, a station whose leaving out alone would move the hand-eye outside the
graph's 95 % ellipsoid is named: the result rests on it (the station jackknife's shifts,
calib/jackknife.py, measured against the model's covariance, which such a station does not widen
the way it widens the jackknife's).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.stats import chi2

from . import keys as K
from .graph import CalibrationGraph, GraphSolution
from .jackknife import JackknifeResult

MIN_REDUNDANCY = 0.05   # a direction the image pins less than this is not tested


@dataclass
class ArmReadingCheck:
    station_id: int
    statistic: float      # w over the median station's variance factor
    limit: float          # chi2 quantile for its degrees of freedom
    dof: int
    correction_deg: float
    correction_mm: float

    @property
    def flagged(self) -> bool:
        return self.statistic > self.limit


def _w_test(v: np.ndarray, P: np.ndarray, Sigma: np.ndarray) -> tuple[float, int]:
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    lam, U = np.linalg.eigh(np.eye(6) - Li @ Sigma @ Li.T)   # whitened redundancy of each direction
    keep = lam > MIN_REDUNDANCY
    z = U[:, keep].T @ (Li @ v)
    return float(np.sum(z ** 2 / lam[keep])), int(keep.sum())


def check_arm_readings(cg: CalibrationGraph, sol: GraphSolution, alpha: float = 0.01,
                       min_stations: int = 8) -> list[ArmReadingCheck]:
    """One check per station with a flange prior; empty with fewer than `min_stations` (no median to trust)."""
    rows = []
    for sid, (T_reported, P) in cg.flange_prior.items():
        v = gtsam.Pose3.Logmap(gtsam.Pose3(T_reported).between(sol.values.atPose3(K.T_BASE_FLANGE(sid))))
        w, dof = _w_test(v, P, sol.covariance(K.T_BASE_FLANGE(sid)))
        rows.append((sid, w, dof, v))
    rows = [r for r in rows if r[2] > 0]
    if len(rows) < min_stations:
        return []
    factor = float(np.median([w / chi2.median(dof) for _, w, dof, _ in rows]))
    if not factor > 0:
        return []
    G = len(rows)
    return [ArmReadingCheck(sid, w / factor, float(chi2.ppf(1 - alpha / G, dof)), dof,
                            float(np.rad2deg(np.linalg.norm(v[:3]))), float(np.linalg.norm(v[3:]) * 1e3))
            for sid, w, dof, v in rows]


def station_warnings(checks: list[ArmReadingCheck], jk: JackknifeResult | None, hand_eye: str,
                     rows: dict[int, dict]) -> list[str]:
    """Warnings for the stations that stand out; each station's row gets its test and its leave-out shift."""
    out = []
    shift = {}
    if jk is not None:
        info = np.linalg.inv(jk.cov_model[:6, :6])
        for sid, d in jk.shifts.items():
            shift[sid] = (float(np.rad2deg(np.linalg.norm(d[:3]))), float(np.linalg.norm(d[3:6]) * 1e3), float(d[:6] @ info @ d[:6]))
            if sid in rows:
                rows[sid]["leave_out"] = {"rot_deg": shift[sid][0], "trans_mm": shift[sid][1], "mahalanobis2": shift[sid][2]}

    def moves(sid: int) -> str:
        return f"; without it {hand_eye} moves {shift[sid][1]:.3f} mm, {shift[sid][0]:.4f} deg" if sid in shift else ""

    for c in checks:
        if c.station_id in rows:
            rows[c.station_id]["arm_test"] = {"statistic": c.statistic, "limit": c.limit, "dof": c.dof}
        if c.flagged:
            out.append(f"station {c.station_id}: its arm reading disagrees with its image by {c.correction_deg:.3f} deg, "
                       f"{c.correction_mm:.3f} mm (test {c.statistic:.0f} > {c.limit:.0f}){moves(c.station_id)}. "
                       "Check that the arm had settled before the image was taken, or leave the station out")
    flagged = {c.station_id for c in checks if c.flagged}
    limit = float(chi2.ppf(0.95, 6))
    for sid, (_, _, m2) in shift.items():
        if m2 > limit and sid not in flagged:
            out.append(f"station {sid}: the result rests on it{moves(sid)}, beyond the solution's 95 % ellipsoid; "
                       "add stations near its pose")
    return out
