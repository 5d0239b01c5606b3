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
of the phantom's runs), so the reported covariance is an envelope: the model's, widened in
every whitened direction where the jackknife's is larger than the jackknife of a world where
the model holds would be. That null is simulated from the same linearisation (the stations'
reduced information), so no threshold is tuned: a 25-station jackknife's largest whitened
eigenvalue averages ~3.4 when nothing is wrong. Measured against 1, as before, the envelope
held the phantom's hand-eye in 100 % of 50 runs (mean Mahalanobis^2 3.7 against chi2(6)'s 6);
against its null, in 98 % (5.1); the marginals alone in 98 % (5.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..robot.errors import DegenerateError
from . import keys as K


@dataclass
class JackknifeResult:
    cov_model: np.ndarray      # the graph's linearised covariance of the requested keys
    cov_jackknife: np.ndarray
    cov: np.ndarray            # the envelope of the two
    inflation: float           # largest variance ratio jackknife / model, against its null (1: the model held)
    stations: int
    shifts: dict[int, np.ndarray]   # station id -> how the keys' tangents move without that station
    null_eigenvalues: np.ndarray | None = None   # the jackknife's whitened eigenvalues when the model holds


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


def envelope(cov_model: np.ndarray, cov_other: np.ndarray, null_eigenvalues: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The model's covariance widened along each of its whitened directions where `cov_other` is
    larger, and the largest variance ratio other / model (>= 1).

    `null_eigenvalues`: what the whitened eigenvalues of `cov_other` are on average, in ascending
    order, when the model holds (`null_jackknife_eigenvalues`); each eigenvalue is then measured
    against its own, not against 1. A jackknife of 25 stations spreads its eigenvalues widely
    when nothing is wrong (hand-eye and board: the largest of 12 averages ~3.4), and widening by
    that raw figure tripled the variance along it (100 % coverage where 95 % was asked).
    Without them the envelope holds both ellipsoids.
    """
    try:
        L = np.linalg.cholesky(cov_model)
    except np.linalg.LinAlgError:
        raise DegenerateError("the calibration's covariance is not positive definite: these stations leave "
                              "some unknown unobserved; add stations that turn the camera about other axes") from None
    M = np.linalg.solve(L, np.linalg.solve(L, cov_other).T)   # L^-1 C L^-T
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    if null_eigenvalues is not None:
        # with fewer stations than unknowns the smallest eigenvalues are zero in both: no evidence there
        null = np.asarray(null_eigenvalues, float)
        w = np.where(null > 1e-3, w / np.maximum(null, 1e-3), 0.0)
    out = L @ (V * np.maximum(w, 1.0)) @ V.T @ L.T
    return 0.5 * (out + out.T), float(max(w.max(), 1.0))


def _sqrt_psd(H: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    return V * np.sqrt(np.maximum(w, 0.0))


def null_jackknife_eigenvalues(Hs: list[np.ndarray], H_shared: np.ndarray, idx: np.ndarray, loo: np.ndarray,
                               draws: int = 200, seed: int = 0) -> np.ndarray:
    """Mean whitened eigenvalues (ascending) of the station jackknife when the model holds.

    Under the linearised model each station's reduced gradient at the true unknowns is N(0, H_c) (its
    whitened residuals are N(0, I)); the solution moves by H^-1 of their sum, which shifts each
    gradient by -H_c dx. Drawn `draws` times, the jackknife is computed exactly as on the data and
    whitened by the model's covariance of `idx`. `loo`: (H - H_c)^-1 of each station, (G, n, n).
    Fixed seed: the same data give the same sigmas.
    """
    rng = np.random.default_rng(seed)
    H_all = H_shared + sum(Hs)
    cov_all = np.linalg.inv(H_all)
    Li = np.linalg.inv(np.linalg.cholesky(cov_all[np.ix_(idx, idx)]))
    G, n = len(Hs), H_all.shape[0]
    Hc = np.array(Hs)                                                      # (G, n, n)
    roots = np.array([_sqrt_psd(H) for H in Hs])
    loo = loo[:, idx, :]                                                   # (G, k, n)
    g = np.einsum("cij,dcj->dci", roots, rng.standard_normal((draws, G, n)))   # (draws, G, n)
    dx = (g.sum(axis=1) + rng.standard_normal((draws, n)) @ _sqrt_psd(H_shared).T) @ cov_all
    g = g - np.einsum("cij,dj->dci", Hc, dx)
    D = np.einsum("cki,dci->dck", loo, g)                                  # (draws, G, k)
    D = D - D.mean(axis=1, keepdims=True)
    E = D @ Li.T                                                           # whitened
    C = (G - 1) / G * np.einsum("dci,dcj->dij", E, E)
    return np.linalg.eigvalsh(C).mean(axis=0)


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
        loo = np.linalg.inv(H_all[None] - np.array(Hs))   # each station's leave-out inverse
        D = -np.einsum("cij,cj->ci", loo, np.array(gs))   # GTSAM linearises to A dx = b with b = -error
        cov_all = np.linalg.inv(H_all)
    except np.linalg.LinAlgError:
        # some station alone observes an unknown: no jackknife to be had. Only where that is exact;
        # where a station nearly alone observes one, its leave-out spread is huge, and
        # station_check names the station the result rests on
        return None
    G = len(D)
    idx = np.concatenate([np.arange(offset[k], offset[k] + dims[k]) for k in keys])
    shifts = {sid: d[idx] for sid, d in zip(sids, D)}
    D = D - D.mean(axis=0)
    jack_all = (G - 1) / G * D.T @ D
    cov_model, cov_jack = cov_all[np.ix_(idx, idx)], jack_all[np.ix_(idx, idx)]
    null = null_jackknife_eigenvalues(Hs, H_shared, idx, loo)
    cov, inflation = envelope(cov_model, cov_jack, null)
    return JackknifeResult(cov_model, cov_jack, cov, inflation, G, shifts, null)
