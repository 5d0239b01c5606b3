"""What leaving out each station does: a station jackknife of the graph, and the covariance it backs.

The graph's marginals are right when its noise model is: independent corners with each image's
own sigma, and the arm's noise through its Jacobian. Real corner errors are not independent
within an image (blur, aliasing and the view's perspective bias neighbouring corners alike), and
then the marginals are too small: on the phantom, their 95 % ellipsoid held the real hand-eye
in 80-90 % of the runs. The jackknife needs no noise model: the spread of the solutions without
one station each measures what the data really pin down.

Linearised at the solution, so it costs one small solve a station, not a re-optimisation:
each station's factors (corners, depth, its flange prior) are reduced to the global unknowns
by eliminating the station's own flange pose (Schur complement), and the solution without
station c moves by (H - H_c)^-1 g_c (H: the reduced information of all, g_c: station c's
reduced gradient). Jackknife covariance (G - 1) / G * sum_c (d_c - mean)(d_c - mean)^T.

With 25 stations the jackknife alone is noisy (its ellipsoid held the real hand-eye in 65-70 %
of the phantom's runs), so the reported covariance is the envelope: the model's, widened in
every direction where the jackknife's is larger (bench/calib.py: 96 % of 50 runs against 86 %
for the marginals alone, mean Mahalanobis^2 5.6 against chi2(6)'s 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from . import keys as K


@dataclass
class JackknifeResult:
    cov_model: np.ndarray      # the graph's linearised covariance of the requested keys
    cov_jackknife: np.ndarray
    cov: np.ndarray            # the envelope of the two
    inflation: float           # largest variance ratio jackknife / model (1: the model held)
    stations: int
    shifts: dict[int, np.ndarray]   # station id -> how the keys' tangents move without that station


def _dim(values: gtsam.Values, key: int) -> int:
    try:
        values.atPose3(key)
        return 6
    except RuntimeError:
        pass
    try:
        return int(np.asarray(values.atVector(key)).size)
    except RuntimeError:
        return 1


def envelope(cov_model: np.ndarray, cov_other: np.ndarray) -> tuple[np.ndarray, float]:
    """The model's covariance widened along each of its whitened directions where `cov_other` is
    larger (so it holds both ellipsoids), and the largest variance ratio other / model (>= 1)."""
    L = np.linalg.cholesky(cov_model)
    M = np.linalg.solve(L, np.linalg.solve(L, cov_other).T)   # L^-1 C L^-T
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    out = L @ (V * np.maximum(w, 1.0)) @ V.T @ L.T
    return 0.5 * (out + out.T), float(max(w.max(), 1.0))


def station_jackknife(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, station_factors: dict[int, list[int]],
                      keys: list[int]) -> JackknifeResult | None:
    """Jackknife covariance of `keys` (their tangents, stacked) over the stations.

    `station_factors`: station id -> the indices of its factors in `graph` (a factor on the
    station's flange pose, its prior, is the station's too); every other factor (priors on
    intrinsics, board scale, depth) is shared. None with fewer than 4 stations.
    """
    if len(station_factors) < 4:
        return None
    own = {K.T_BASE_FLANGE(sid): sid for sid in station_factors}
    own = {k: sid for k, sid in own.items() if values.exists(k)}
    lin: dict[int | None, list] = {}
    owner = {i: sid for sid, idx in station_factors.items() for i in idx}
    global_keys: list[int] = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        fkeys = [int(k) for k in f.keys()]
        A, b = f.linearize(values).jacobian()
        sid = owner.get(i, next((own[k] for k in fkeys if k in own), None))
        lin.setdefault(sid, []).append((fkeys, np.asarray(A), np.asarray(b)))
        global_keys += [k for k in fkeys if k not in own and k not in global_keys]
    dims = {k: _dim(values, k) for k in global_keys + list(own)}
    offset, n = {}, 0
    for k in global_keys:
        offset[k] = n
        n += dims[k]

    def columns(fkeys, A):
        """A split into the global unknowns' columns and the station's own flange pose's."""
        Ag, Af, c = np.zeros((A.shape[0], n)), np.zeros((A.shape[0], 6)), 0
        for k in fkeys:
            d = dims[k]
            if k in own:
                Af = A[:, c:c + d]
            else:
                Ag[:, offset[k]:offset[k] + d] = A[:, c:c + d]
            c += d
        return Ag, Af

    H_shared = np.zeros((n, n))
    for fkeys, A, _ in lin.get(None, []):
        Ag, _ = columns(fkeys, A)
        H_shared += Ag.T @ Ag
    Hs, gs, sids = [], [], []
    for sid in station_factors:
        parts = [columns(fk, A) + (b,) for fk, A, b in lin.get(sid, [])]
        if not parts:
            continue
        Ag = np.vstack([p[0] for p in parts])
        Af = np.vstack([p[1] for p in parts])
        b = np.concatenate([p[2] for p in parts])
        H, g = Ag.T @ Ag, Ag.T @ b
        if np.any(Af):   # eliminate the station's own flange pose
            Hff, Hgf = Af.T @ Af, Ag.T @ Af
            H = H - Hgf @ np.linalg.solve(Hff, Hgf.T)
            g = g - Hgf @ np.linalg.solve(Hff, Af.T @ b)
        Hs.append(H)
        gs.append(g)
        sids.append(sid)
    H_all = H_shared + sum(Hs)
    try:
        D = np.array([np.linalg.solve(H_all - H, g) for H, g in zip(Hs, gs)])
        cov_all = np.linalg.inv(H_all)
    except np.linalg.LinAlgError:
        return None   # some station alone observes an unknown: no jackknife to be had
    G = len(D)
    idx = np.concatenate([np.arange(offset[k], offset[k] + dims[k]) for k in keys])
    shifts = {sid: d[idx] for sid, d in zip(sids, D)}
    D = D - D.mean(axis=0)
    jack_all = (G - 1) / G * D.T @ D
    cov_model, cov_jack = cov_all[np.ix_(idx, idx)], jack_all[np.ix_(idx, idx)]
    cov, inflation = envelope(cov_model, cov_jack)
    return JackknifeResult(cov_model, cov_jack, cov, inflation, G, shifts)
