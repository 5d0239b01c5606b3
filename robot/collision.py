"""Link, tool and camera collision geometry as capsules, read from a configuration file.

A capsule is a segment a-b fixed in one link frame (or the probe tip frame) and a radius.
`collision_rm65.yaml` (package data) describes the RM65-6F with probe and D435i; pass another
file for another mount. Both the numpy (checking) and casadi (IK constraint) forms of the
capsule end points are built from the same `CollisionModel`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from ..datasets.io import FormatError
from .kinematics import ArmModel, link_frames

KINDS = ("link", "tool", "camera")
PROBE_FRAME = "probe"


@dataclass(frozen=True)
class Capsule:
    name: str
    kind: str                 # link | tool | camera
    frame: int | str          # link index 0..dof, or "probe"
    a: np.ndarray             # (3,) in `frame`
    b: np.ndarray
    radius_m: float


@dataclass(frozen=True)
class CollisionModel:
    model_name: str
    margin_m: float
    capsules: tuple[Capsule, ...]
    transit_capsules: tuple[Capsule, ...] = ()   # checked on joint moves only (the probe head)
    source: str | None = None     # the file it was read from; None: the packaged model
    sha256: str = ""              # of that file's text, for a plan to name the model it was made with

    def names(self) -> list[str]:
        return [c.name for c in self.capsules]


def head_reach_m(cm: CollisionModel, T_flange_probe: np.ndarray) -> float:
    """How far the probe head (`transit_capsules` fixed to the tool: probe or flange frame) reaches
    past the tip along the probe axis (+z); 0 for a head whose face ends in the tip plane, 0 without
    a head. At an approach pose over flat skin the head's clearance is the stand-off less this."""
    T_probe_flange = np.linalg.inv(np.asarray(T_flange_probe, dtype=float))
    reach = [0.0]
    for c in cm.transit_capsules:
        if c.frame == PROBE_FRAME:
            z = [c.a[2], c.b[2]]
        elif c.frame == 6:
            z = [(T_probe_flange[:3, :3] @ p + T_probe_flange[:3, 3])[2] for p in (c.a, c.b)]
        else:                 # on a link before the flange: not rigid with the probe, not its head
            continue
        reach.append(max(z) + c.radius_m)
    return float(max(reach))


DEFAULT_FILE = "collision_rm65.yaml"
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml's safe loader: same result, ~10x faster


def load_collision_model(path: Path | str | None = None) -> CollisionModel:
    """Read a capsule file; without a path, the packaged RM65-6F model."""
    if path is None:
        text = resources.files(__package__).joinpath(DEFAULT_FILE).read_text(encoding="utf-8")
        where = Path(DEFAULT_FILE)
    else:
        where = Path(path)
        if not where.is_file():
            raise FormatError(where, None, "file not found")
        try:
            text = where.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise FormatError(where, None, f"expected a UTF-8 YAML capsule file (byte {e.start} is not UTF-8)") from None
    try:
        doc = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as e:
        raise FormatError(where, None, f"not valid YAML ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("capsules"), list) or not doc["capsules"]:
        raise FormatError(where, "capsules", "expected a non-empty list of capsules")
    caps = _capsules(where, doc["capsules"], "capsules")
    extra = doc.get("transit_capsules") or []
    if not isinstance(extra, list):
        raise FormatError(where, "transit_capsules", "expected a list of capsules")
    transit = _capsules(where, extra, "transit_capsules")
    margin = doc.get("margin_m", 0.02)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < 1:
        raise FormatError(where, "margin_m", f"expected a clearance in metres (0 to 1), got {margin!r}")
    return CollisionModel(str(doc.get("model", "")), float(margin), tuple(caps), tuple(transit),
                          None if path is None else str(where.resolve()), hashlib.sha256(text.encode()).hexdigest())


def _capsules(where: Path, items: list, key: str) -> list[Capsule]:
    caps = []
    for i, c in enumerate(items):
        field = f"{key}[{i}]"
        if not isinstance(c, dict):
            raise FormatError(where, field, "expected a mapping with name, kind, frame, a, b, radius")
        for k in ("name", "kind", "frame", "a", "b", "radius"):
            if k not in c:
                raise FormatError(where, f"{field}.{k}", "missing")
        if c["kind"] not in KINDS:
            raise FormatError(where, f"{field}.kind", f"expected one of {KINDS}, got {c['kind']!r}")
        frame = c["frame"]
        if not (frame == PROBE_FRAME or (isinstance(frame, int) and 0 <= frame <= 6)):
            raise FormatError(where, f"{field}.frame", f"expected a link index 0..6 or 'probe', got {frame!r}")
        try:
            a = np.asarray(c["a"], dtype=float).reshape(3)
            b = np.asarray(c["b"], dtype=float).reshape(3)
            r = float(c["radius"])
        except (TypeError, ValueError):
            raise FormatError(where, field, "a and b must be 3 numbers, radius a number") from None
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and 0 < r < 0.5):
            raise FormatError(where, field, f"radius must be in (0, 0.5) m, got {r}")
        caps.append(Capsule(str(c["name"]), c["kind"], frame, a, b, r))
    return caps


def capsule_segments(model: ArmModel, cm: CollisionModel, q: np.ndarray, T_flange_probe: np.ndarray) -> np.ndarray:
    """(C,2,3) end points in the base frame for joint angles q (6,), numpy."""
    frames = link_frames(model, q)
    T_probe = frames[-1] @ T_flange_probe
    out = np.empty((len(cm.capsules), 2, 3))
    for i, c in enumerate(cm.capsules):
        T = T_probe if c.frame == PROBE_FRAME else frames[c.frame]
        out[i, 0] = T[:3, :3] @ c.a + T[:3, 3]
        out[i, 1] = T[:3, :3] @ c.b + T[:3, 3]
    return out


def capsule_segments_sx(model: ArmModel, cm: CollisionModel, q, T_flange_probe: np.ndarray) -> list:
    """The same end points as casadi 3-vectors: list of (a, b) pairs."""
    import casadi as ca     # only the Ipopt path needs casadi (0.2 s to import)

    from .symbolic import link_frames_sx
    frames = link_frames_sx(model, q)
    T_probe = frames[-1] @ ca.DM(np.asarray(T_flange_probe, dtype=float))
    out = []
    for c in cm.capsules:
        T = T_probe if c.frame == PROBE_FRAME else frames[c.frame]
        R, t = T[:3, :3], T[:3, 3]
        out.append((R @ ca.DM(c.a) + t, R @ ca.DM(c.b) + t))
    return out


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points (N,3) to the segment a-b."""
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(len(points)) if L2 == 0 else np.clip((points - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
