"""How much one calibration station tells about the hand-eye: its Fisher information, arm noise included.

The reprojection factor's own Jacobians at a nominal solution give the corners' information about
[T_flange_cam, T_base_board, board scale] (13 unknowns, tangent [rot, trans] as the graph's).
The station's flange pose is an unknown too, under the arm's prior P; marginalising it gives
    I = J^T (sigma^2 I + J_F P J_F^T)^-1 J,
so a station whose information the arm's own noise would swamp counts for little (corners alone
would credit a near-duplicate view with the full corner information). Woodbury keeps it 6 x 6.
Used by the greedy D-optimal choice of stations (`ugrt calib plan`, the phantom's station set).
"""

from __future__ import annotations

import numpy as np

from .factors import reprojection_residual

N_UNKNOWNS = 13   # hand-eye 6, target 6, board scale 1


def station_information(X: np.ndarray, W: np.ndarray, F: np.ndarray, points_board: np.ndarray, k_pinhole: np.ndarray,
                        sigma_px: float, flange_cov6: np.ndarray | None = None) -> np.ndarray:
    """(13, 13) information of one eye-in-hand image about [X, W, board scale], flange pose marginalised."""
    P = np.asarray(points_board, float)
    _, dX, dW, dF, _, dS = reprojection_residual("eye-in-hand", X, W, F, k_pinhole, 1.0, P, np.zeros((P.shape[0], 2)))
    m = 2 * P.shape[0]
    J = np.concatenate([dX.reshape(m, 6), dW.reshape(m, 6), dS.reshape(m, 1)], axis=1) / sigma_px
    info = J.T @ J
    if flange_cov6 is None:
        return info
    JF = dF.reshape(m, 6) / sigma_px
    B = J.T @ JF
    return info - B @ np.linalg.solve(np.linalg.inv(flange_cov6) + JF.T @ JF, B.T)


def hand_eye_cov(info: np.ndarray) -> np.ndarray:
    """6x6 covariance of the hand-eye with the target pose and the board scale marginalised."""
    return np.linalg.inv(info)[:6, :6]


def hand_eye_logdet(info: np.ndarray) -> float:
    """log det of `hand_eye_cov(info)` without an inverse, +inf where the hand-eye is unobservable.

    By the Schur complement det(info) = det(info_rest) det(S) and the hand-eye covariance is S^-1,
    so its log det is logdet(info_rest) - logdet(info). A near-singular sum (the first stations of
    a greedy pick, under a tiny ridge) made the inverse fail outright on some LAPACK builds.
    """
    s_all, l_all = np.linalg.slogdet(info)
    s_rest, l_rest = np.linalg.slogdet(info[6:, 6:])
    if s_all <= 0 or s_rest <= 0:
        return float("inf")
    return float(l_rest - l_all)


def weak_prior() -> np.ndarray:
    """(13, 13) information of what is known before calibrating: the hand-eye within ~10 deg and
    0.1 m of the mount's drawing, the board within ~30 deg and 1 m, its print within 1 %.

    It defines the first greedy steps, before two stations make the hand-eye observable, in sound
    arithmetic: under a 1e-6 ridge those steps were decided by round-off (a 1e-5 ridge picked other
    stations, and each LAPACK build its own). A station's information is ~1e6-1e9 times larger, so
    the prior does not steer the choice once the hand-eye is observed."""
    sig = np.r_[[np.radians(10.0)] * 3, [0.1] * 3, [np.radians(30.0)] * 3, [1.0] * 3, [0.01]]
    return np.diag(1.0 / sig ** 2)


def greedy_d_optimal(infos: list[np.ndarray], n: int, prior: np.ndarray | None = None) -> list[int]:
    """Indices of n stations, each step the one that most lowers log det of the hand-eye covariance.

    `prior` (default: `weak_prior()`) is added to the sum."""
    info = weak_prior() if prior is None else np.asarray(prior, float).copy()
    chosen: list[int] = []
    free = list(range(len(infos)))
    for _ in range(min(n, len(infos))):
        vals = [hand_eye_logdet(info + infos[i]) for i in free]
        best = free[int(np.argmin(vals))]
        chosen.append(best)
        free.remove(best)
        info = info + infos[best]
    return chosen
