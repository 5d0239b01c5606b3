"""A sampling-based joint-space route between two configurations (RRT-Connect, then shortcuts).

Why: the joint moves check the probe head. Between two approach poses on a strongly curved flank
(or from there back to the start) the straight joint line, the lines lifted along the probe axis
and the route via the start pose can all sweep the head through the skin, while a route with a
few intermediate configurations clears it. The planner tries those fixed routes first and asks
this module only when they all fail.

What: two trees, rooted at the two ends, grow towards uniform samples inside the joint box it is
given (the IK's joint-limit margins); a new node is kept only when `node_ok` accepts it and the
edge to it passes `edge_ok` (the planner passes `approach.joint_path_check`, the probe head
included, with the approach-pose allowance only on edges that touch such an end). After each
extension the other tree is pulled towards the new node step by step; when they meet, the route
is shortcut (each waypoint joined to the farthest later one whose direct line passes) so the arm
takes few, short joint moves.

The work is bounded by the number of edge checks (each is one `joint_path_check`, a few ms), not by
wall time, so the same rng state gives the same route on any machine.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

EdgeOk = Callable[[np.ndarray, np.ndarray], bool]


class _Budget:
    """Counts edge checks; `edge_ok` is the only costly call."""

    def __init__(self, edge_ok: EdgeOk, max_checks: int):
        self.edge_ok, self.left = edge_ok, max_checks

    def __call__(self, p: np.ndarray, q: np.ndarray) -> bool:
        self.left -= 1
        return self.edge_ok(p, q)


def _step_towards(p: np.ndarray, q: np.ndarray, step_rad: float) -> tuple[np.ndarray, bool]:
    """p moved towards q by at most step_rad on every joint (movej's time is set by the largest
    joint motion, so steps are measured that way); True when it reaches q."""
    d = q - p
    m = float(np.max(np.abs(d)))
    if m <= step_rad:
        return q.copy(), True
    return p + d * (step_rad / m), False


def _nearest(nodes: list[np.ndarray], q: np.ndarray) -> int:
    return int(np.argmin(np.linalg.norm(np.asarray(nodes) - q, axis=1)))


def _extend(nodes, parents, q_target, step_rad, edge_ok, node_ok):
    """One step of the tree towards q_target: (index of the new node or None, reached q_target)."""
    i = _nearest(nodes, q_target)
    q_new, reached = _step_towards(nodes[i], q_target, step_rad)
    if not node_ok(q_new) or not edge_ok(nodes[i], q_new):
        return None, False
    nodes.append(q_new)
    parents.append(i)
    return len(nodes) - 1, reached


def _branch(nodes, parents, i) -> list[np.ndarray]:
    """Root ... node i."""
    out = []
    while i >= 0:
        out.append(nodes[i])
        i = parents[i]
    return out[::-1]


def shortcut(path: list[np.ndarray], edge_ok: EdgeOk) -> list[np.ndarray]:
    """Join each waypoint to the farthest later one whose direct line passes `edge_ok`
    (neighbours are known to pass). Keeps the ends."""
    out, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not edge_ok(path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return out


def rrt_connect(q_a: np.ndarray, q_b: np.ndarray, lower: np.ndarray, upper: np.ndarray, edge_ok: EdgeOk,
                rng: np.random.Generator, node_ok: Callable[[np.ndarray], bool] = lambda q: True,
                step_rad: float = np.radians(20.0), max_checks: int = 150) -> list[np.ndarray] | None:
    """Joint waypoints q_a, ..., q_b (the ends are the given arrays) whose consecutive lines all
    pass `edge_ok`, every intermediate one inside [lower, upper] and accepted by `node_ok`; None
    when `max_checks` edge checks find none (the shortcuts then take at most n^2 / 2 more for
    the n waypoints found). The ends are not given to `node_ok`: they are the caller's.

    edge_ok(p, q) gets the ends unchanged when an edge touches one, so it can recognise them
    (np.array_equal) and apply what holds only there.
    """
    q_a, q_b = np.asarray(q_a, dtype=float), np.asarray(q_b, dtype=float)
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    check = _Budget(edge_ok, max_checks)
    trees = [([q_a], [-1]), ([q_b], [-1])]       # (nodes, parent indices); tree 0 grows from q_a first
    from_a = True                                 # whether trees[0] is the one rooted at q_a
    while check.left > 0:
        q_rand = rng.uniform(lower, upper)      # only a direction to grow in: the new node is checked
        (na, pa), (nb, pb) = trees
        i_new, _ = _extend(na, pa, q_rand, step_rad, check, node_ok)
        if i_new is not None:
            # pull the other tree towards the new node until it gets there or is blocked
            while check.left > 0:
                j, reached = _extend(nb, pb, na[i_new], step_rad, check, node_ok)
                if j is None:
                    break
                if reached:
                    half_a, half_b = _branch(na, pa, i_new), _branch(nb, pb, pb[j])
                    path = half_a + half_b[::-1]
                    if not from_a:
                        path = path[::-1]
                    return shortcut(path, edge_ok)
        trees.reverse()
        from_a = not from_a
    return None
