"""Exact segment-to-point-cloud distances through a two-level voxel hierarchy.

The capsule check needs, for each capsule axis, the exact distance to a cloud of ~25k points,
but only when the capsule comes near the cloud. A k-d tree answers it one axis sample at a
time, and nearest-point queries a few centimetres off a thin shell of points are slow (tens of
microseconds each). Here the cloud is grouped into fine voxels, and those into coarse cells;
each group keeps its centroid and the largest distance of a member point from it (its radius).
The distance to a segment is 1-Lipschitz in the point, so every member of a group lies at
least `dist(centroid, segment) - radius` and some member at most `+ radius` from the segment.
Branch and bound, vectorised over all segments at once: coarse cells against every segment,
then the fine voxels of the cells that can still hold the nearest point (or come within the
watch distance), then the exact distances of those voxels' points.
"""

from __future__ import annotations

import numpy as np

from .transforms import bounds

EPS_M = 1e-7     # slack on every pruning test: rounding never prunes a group that may hold the minimum


def point_segment_distances(P: np.ndarray, A: np.ndarray, AB: np.ndarray) -> np.ndarray:
    """Distances of points P (...,3) to segments A + [0,1] AB (broadcast), elementwise."""
    L2 = np.einsum("...j,...j->...", AB, AB)
    t = np.clip(np.einsum("...j,...j->...", P - A, AB) / np.maximum(L2, 1e-300), 0.0, 1.0)
    return np.linalg.norm(P - (A + t[..., None] * AB), axis=-1)


def _all_pairs_distances(C: np.ndarray, A: np.ndarray, AB: np.ndarray) -> np.ndarray:
    """(K,N) distances of every point C (N,3) to every segment A + [0,1] AB (K,3), from matrix
    products (fast; cancellation costs < 1e-7 m, inside EPS_M: only for pruning)."""
    L2 = np.einsum("ij,ij->i", AB, AB)[:, None]
    CA = AB @ C.T - np.einsum("ij,ij->i", A, AB)[:, None]                     # (C - A) . AB
    t = np.clip(CA / np.maximum(L2, 1e-300), 0.0, 1.0)
    d2 = (np.einsum("ij,ij->i", C, C)[None] - 2.0 * (A @ C.T) + np.einsum("ij,ij->i", A, A)[:, None]
          - t * (2.0 * CA - t * L2))
    return np.sqrt(np.maximum(d2, 0.0))


def _sorted_min(values: np.ndarray, seg: np.ndarray, K: int) -> np.ndarray:
    """Per segment 0..K-1 the smallest of `values` whose `seg` (sorted) is it; inf for none."""
    out = np.full(K, np.inf)
    if len(seg):
        first = np.r_[0, np.nonzero(seg[1:] != seg[:-1])[0] + 1]
        out[seg[first]] = np.minimum.reduceat(values, first)
    return out


def _expand(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For groups given by (start, count) ranges: the owning row of every member and its index."""
    owner = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    return owner, starts[owner] + np.arange(int(counts.sum())) - first[owner]


class CloudDistance:
    """Segment-to-cloud distances for one point cloud (N,3); built once, queried many times.

    Levels, finest first: voxels of `fine_m`, then groups of `ratios[0]`^3 voxels, then of
    `ratios[1]`^3 of those, ... Points are sorted so that every group's members (points, or
    groups of the level below) are contiguous.
    """

    def __init__(self, points: np.ndarray, fine_m: float = 0.01, ratios: tuple[int, ...] = (4,)):
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        k = ((P - bounds(P)[0]) * (1.0 / fine_m)).astype(np.int64)     # >= 0: truncation floors
        flats, spans = [], []
        for ratio in (1,) + tuple(ratios):
            k = k // ratio
            span = bounds(k)[1] + 1
            flats.append((k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2])
            spans.append(int(np.prod(span)))
        # Sort by the coarsest group, then the next, ... (a group lies inside one coarser group).
        key = np.zeros(len(P), np.int64)
        for flat, span in zip(flats[::-1], spans[::-1]):
            key = key * span + flat
        order = np.argsort(key, kind="stable")
        P = P[order]
        self.points = P
        self.levels = []                     # finest first: (centre, radius, rep, child start, child count)
        starts = np.arange(len(P))           # the members of the finest level: points
        for flat in flats:
            flat = flat[order][starts]
            first = np.r_[0, np.nonzero(flat[1:] != flat[:-1])[0] + 1]    # groups, in members
            centre, radius, rep = _group_spheres(P, starts[first])
            self.levels.append((centre, radius, rep, first, np.diff(np.r_[first, len(starts)])))
            starts = starts[first]

    def distances(self, A: np.ndarray, B: np.ndarray, watch_m: np.ndarray, offset_m: np.ndarray | None = None,
                  group: np.ndarray | None = None) -> np.ndarray:
        """Distance of each segment A[k]-B[k] (K,3) to the cloud: exact where it is <= watch_m[k],
        otherwise a lower bound that exceeds watch_m[k].

        With `group` (K,) ints, only the smallest `distance - offset_m` of each group needs to be
        exact: a segment that provably cannot be its group's smallest may get a lower bound
        instead (one that still exceeds the group's smallest value).
        """
        A = np.asarray(A, dtype=float)
        AB = np.asarray(B, dtype=float) - A
        K = len(A)
        watch = np.broadcast_to(np.asarray(watch_m, dtype=float), (K,))
        off = np.zeros(K) if offset_m is None else np.broadcast_to(np.asarray(offset_m, dtype=float), (K,))
        # The coarsest groups against every segment.
        centre, radius, rep, start, count = self.levels[-1]
        D = _all_pairs_distances(centre, A, AB)                                         # (K,G)
        near = np.argmin(D, axis=1)                    # that group's representative bounds from above
        upper = np.minimum((D + radius).min(axis=1), point_segment_distances(rep[near], A, AB))
        lb = D - radius
        keep = lb <= self._limit(upper, watch, off, group)[:, None]
        lower = np.where(keep, np.inf, lb).min(axis=1)            # smallest bound over the pruned groups
        seg, idx = np.nonzero(keep)
        owner, idx = _expand(start[idx], count[idx])
        seg = seg[owner]                     # stays sorted: every step below keeps the order
        for level in range(len(self.levels) - 2, -1, -1):
            centre, radius, rep, start, count = self.levels[level]
            lb = point_segment_distances(centre[idx], A[seg], AB[seg]) - radius[idx]
            cand = lb <= self._limit(upper, watch, off, group)[seg]
            # Tighter upper bounds from the representatives of the groups that may hold the nearest.
            sc = seg[cand]
            upper = np.minimum(upper, _sorted_min(point_segment_distances(rep[idx[cand]], A[sc], AB[sc]), sc, K))
            keep = lb <= self._limit(upper, watch, off, group)[seg]
            lower = np.minimum(lower, _sorted_min(lb[~keep], seg[~keep], K))
            owner, idx = _expand(start[idx[keep]], count[idx[keep]])
            seg = seg[keep][owner]
        # idx now indexes points: their exact distances.
        best = _sorted_min(point_segment_distances(self.points[idx], A[seg], AB[seg]), seg, K)
        # best is exact when it is within watch (every pruned point is farther than it or than
        # watch); beyond watch, the pruned groups' bound may undercut it.
        return np.minimum(best, lower)

    @staticmethod
    def _limit(upper, watch, off, group):
        """Per segment: groups whose lower bound exceeds this cannot hold a distance that matters."""
        limit = np.minimum(upper, watch)
        if group is not None:
            if not group.any():                        # one group: the smallest over all
                limit = np.minimum(limit, (upper - off).min() + off)
            else:
                g_upper = np.full(int(group.max()) + 1, np.inf)
                np.minimum.at(g_upper, group, upper - off)
                limit = np.minimum(limit, g_upper[group] + off)
        return limit + EPS_M


def _group_spheres(P: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For runs of points starting at `starts`: centroid, largest distance of a member from it,
    and the member nearest it (a real point: its distance to a segment bounds the run's)."""
    counts = np.diff(np.r_[starts, len(P)])
    owner = np.repeat(np.arange(len(starts)), counts)
    centre = np.add.reduceat(P, starts, axis=0) / counts[:, None]
    d = P - centre[owner]
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    nearest = np.minimum.reduceat(r, starts)
    rep = np.minimum.reduceat(np.where(r == nearest[owner], np.arange(len(P)), len(P)), starts)
    return centre, np.maximum.reduceat(r, starts), P[rep]
