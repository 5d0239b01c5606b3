"""The scene a plan was made with, named in plan.json so that `ugrt move` can measure again.

`plan.extra["scene"] = {"file": ..., "sha256": ...}`: the PLY of the body and couch surface in the
base frame (a path relative to the plan's folder when it lies inside it) and its digest. A file
that changed since planning is refused rather than trusted.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from ..datasets.io import FormatError
from .plan import Plan


def file_sha256(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record_scene(plan: Plan, scene_file: Path | str, plan_file: Path | str) -> None:
    """Name `scene_file` (as it is now) in the plan that will be written to `plan_file`."""
    scene_file, folder = Path(scene_file).resolve(), Path(plan_file).resolve().parent
    try:
        name = os.path.relpath(scene_file, folder) if scene_file.is_relative_to(folder) else str(scene_file)
    except ValueError:
        name = str(scene_file)
    plan.extra["scene"] = {"file": name, "sha256": file_sha256(scene_file)}


def recorded_scene(plan: Plan, plan_file: Path | str) -> Path | None:
    """The scene file the plan names (checked against its digest), or None when it names none."""
    rec = plan.extra.get("scene")
    if rec is None:
        return None
    if not (isinstance(rec, dict) and isinstance(rec.get("file"), str) and isinstance(rec.get("sha256"), str)):
        raise FormatError(Path(plan_file), "scene", 'expected {"file": path, "sha256": hex digest}')
    path = Path(plan_file).resolve().parent / rec["file"]
    if not path.is_file():
        raise FormatError(Path(plan_file), "scene.file", f"the scene the plan was made with, {path}, is missing")
    if file_sha256(path) != rec["sha256"]:
        raise FormatError(path, None, "this scene changed after the plan was made (sha256 differs from "
                                      "plan.json's scene.sha256): re-plan, or pass the scene with --scene")
    return path


def write_plan_with_scene(plan_file: Path | str, plan: Plan, points_base) -> Path:
    """plan.json and the surface it was planned against (`<stem>_scene.ply` beside it), written
    together or not at all; returns the scene's path."""
    from ..datasets.io import atomic_write_all, ply_bytes
    from .plan import write_plan

    plan_file = Path(plan_file)
    scene_file = plan_file.with_name(plan_file.stem + "_scene.ply")
    data = ply_bytes(points_base, comment="ugrt: the body surface the plan was made with, base frame, metres")
    plan.extra["scene"] = {"file": scene_file.name, "sha256": hashlib.sha256(data).hexdigest()}
    atomic_write_all([(scene_file, lambda p: p.write_bytes(data)), (plan_file, lambda p: write_plan(p, plan))])
    return scene_file
