"""Ground truth of a synthetic session: read only by `evaluate`, tests and benchmarks.

`T_flange_cam` and `T_base_board` are null where the world has no such pose: an eye-to-hand camera
is not on the flange and its board rides on the flange (the extras `T_base_cam` and
`T_flange_board` carry that truth), and a session without calibration stations has no board.
Older files wrote identity placeholders there; the reader gives None for them too, so no reader
takes a placeholder for a fact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .io import FormatError, as_float, as_pose, as_vector, atomic_write_json, get, read_json
from .session import MOUNTS

TRUTH_SCHEMA = "ugrt.truth/1"


@dataclass
class TruthTarget:
    name: str
    region: int
    ct_m: np.ndarray
    base_m: np.ndarray
    normal_base: np.ndarray


@dataclass
class Truth:
    T_flange_cam: np.ndarray | None     # None: eye-to-hand
    T_base_board: np.ndarray | None     # None: eye-to-hand, or no calibration stations
    T_base_ct: np.ndarray
    tumor_ct_m: np.ndarray
    tumor_base_m: np.ndarray
    targets: list[TruthTarget]
    stations_T_base_flange: list[np.ndarray]
    views_T_base_flange: list[np.ndarray]
    depth_scale: float = 1.0
    depth_offset_m: float = 0.0
    noise: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. "T_base_cam" for eye-to-hand
    mount: str = "eye-in-hand"
    path: Path | None = field(default=None, compare=False)  # the truth.json it was read from (for messages)

    def to_json(self) -> dict:
        d = {"schema": TRUTH_SCHEMA, "mount": self.mount,
             "T_flange_cam": self.T_flange_cam, "T_base_board": self.T_base_board,
             "T_base_ct": self.T_base_ct, "depth_scale": self.depth_scale, "depth_offset_m": self.depth_offset_m,
             "tumor": {"ct_m": self.tumor_ct_m, "base_m": self.tumor_base_m},
             "targets": [{"name": t.name, "region": t.region, "ct_m": t.ct_m, "base_m": t.base_m,
                          "normal_base": t.normal_base} for t in self.targets],
             "stations_T_base_flange": self.stations_T_base_flange,
             "views_T_base_flange": self.views_T_base_flange, "noise": self.noise}
        d.update(self.extra)
        return d


def write_truth(truth_dir: Path, truth: Truth) -> None:
    atomic_write_json(Path(truth_dir) / "truth.json", truth.to_json())


def read_truth(truth_dir: Path | str) -> Truth:
    path = Path(truth_dir) / "truth.json"
    d = read_json(path)
    if get(d, "schema", path) != TRUTH_SCHEMA:
        raise FormatError(path, "schema", f"expected {TRUTH_SCHEMA!r}, got {d.get('schema')!r}")
    tumor = get(d, "tumor", path)
    targets = []
    for i, t in enumerate(get(d, "targets", path)):
        pre = f"targets[{i}]."
        targets.append(TruthTarget(str(get(t, "name", path, pre)), int(get(t, "region", path, pre)),
                                   as_vector(get(t, "ct_m", path, pre), path, pre + "ct_m", 3),
                                   as_vector(get(t, "base_m", path, pre), path, pre + "base_m", 3),
                                   as_vector(get(t, "normal_base", path, pre), path, pre + "normal_base", 3)))
    known = {"schema", "mount", "T_flange_cam", "T_base_board", "T_base_ct", "depth_scale", "depth_offset_m",
             "tumor", "targets", "stations_T_base_flange", "views_T_base_flange", "noise"}
    mount = d.get("mount", "eye-in-hand")
    if mount not in MOUNTS:
        raise FormatError(path, "mount", f"expected one of {MOUNTS}, got {mount!r}")
    stations = [as_pose(T, path, f"stations_T_base_flange[{i}]")
                for i, T in enumerate(d.get("stations_T_base_flange", []))]
    eye_in_hand = mount == "eye-in-hand"
    return Truth(
        T_flange_cam=_pose_where_it_applies(d, "T_flange_cam", path, eye_in_hand, "an eye-in-hand camera"),
        T_base_board=_pose_where_it_applies(d, "T_base_board", path, eye_in_hand and bool(stations),
                                            "the board of an eye-in-hand session's calibration stations"),
        T_base_ct=as_pose(get(d, "T_base_ct", path), path, "T_base_ct"),
        tumor_ct_m=as_vector(get(tumor, "ct_m", path, "tumor."), path, "tumor.ct_m", 3),
        tumor_base_m=as_vector(get(tumor, "base_m", path, "tumor."), path, "tumor.base_m", 3),
        targets=targets,
        stations_T_base_flange=stations,
        views_T_base_flange=[as_pose(T, path, f"views_T_base_flange[{i}]")
                             for i, T in enumerate(d.get("views_T_base_flange", []))],
        depth_scale=as_float(d.get("depth_scale", 1.0), path, "depth_scale", lo=0.5, hi=1.5),
        depth_offset_m=as_float(d.get("depth_offset_m", 0.0), path, "depth_offset_m", lo=-0.1, hi=0.1),
        noise=dict(d.get("noise", {})),
        extra={k: v for k, v in d.items() if k not in known},
        mount=mount,
        path=path,
    )


def _pose_where_it_applies(d: dict, key: str, path: Path, applies: bool, what: str) -> np.ndarray | None:
    """The pose `key` where the world has it (required, never null), else None, whatever the file
    holds there (older files: an identity placeholder)."""
    if not applies:
        return None
    value = get(d, key, path)
    if value is None:
        raise FormatError(path, key, f"expected a 4x4 pose (the truth of {what}), got null")
    return as_pose(value, path, key)
