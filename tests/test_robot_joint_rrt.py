"""The sampled joint-space route (robot/joint_rrt.py): around an obstacle the straight line hits,
inside the joint box, the same route for the same seed, None when there is no way through."""

import numpy as np

from ugrt.robot.joint_rrt import rrt_connect

LO, HI = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
Q_A, Q_B = np.array([-0.8, 0.0]), np.array([0.8, 0.0])


def _clear_of_disc(p, q, r=0.4):
    """The line p -> q keeps out of the disc of radius r at the origin (sampled finely)."""
    s = np.linspace(0.0, 1.0, 200)[:, None]
    return bool(np.all(np.linalg.norm(p + s * (q - p), axis=1) > r))


def _route(seed, **kw):
    return rrt_connect(Q_A, Q_B, LO, HI, _clear_of_disc, np.random.default_rng(seed),
                       step_rad=0.3, max_checks=400, **kw)


def test_goes_around_the_obstacle_inside_the_limits():
    assert not _clear_of_disc(Q_A, Q_B)
    path = _route(0)
    assert path is not None and len(path) >= 3
    assert path[0] is Q_A and path[-1] is Q_B          # the ends as given (the planner recognises them)
    for p, q in zip(path[:-1], path[1:]):
        assert _clear_of_disc(p, q)
    P = np.array(path)
    assert np.all(P >= LO) and np.all(P <= HI)
    # shortcut: no waypoint can be skipped (each one's neighbours do not see each other)
    for i in range(1, len(path) - 1):
        assert not _clear_of_disc(path[i - 1], path[i + 1])


def test_deterministic_with_the_seed():
    a, b = _route(7), _route(7)
    assert len(a) == len(b) and all(np.array_equal(p, q) for p, q in zip(a, b))


def test_node_check_and_no_way_through():
    path = _route(3, node_ok=lambda q: q[1] >= 0.0)    # only over the top
    assert path is not None and all(q[1] >= 0.0 for q in path[1:-1])
    wall = lambda p, q: _clear_of_disc(p, q) and np.all(np.abs(p[0] + np.linspace(0, 1, 50) * (q[0] - p[0])) > 0.05)
    assert rrt_connect(Q_A, Q_B, LO, HI, wall, np.random.default_rng(0), max_checks=100) is None
