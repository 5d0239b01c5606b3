"""What a plan was made with, named in plan.json so that `ugrt move` can measure again.

`plan.extra["scene"] = {"file": ..., "sha256": ...}`: the PLY of the body and couch surface in the
base frame (a path relative to the plan's folder when it lies inside it) and its digest.
`plan.extra["collision"] = {"file": ..., "sha256": ...}`: the capsule file of arm and probe (null:
the packaged model) and the digest of its text. A file that changed since planning is refused
rather than trusted, and so is a capsule file other than the plan's.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from ..datasets.io import FormatError
from .collision import CollisionModel, load_collision_model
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


def _record(plan: Plan, plan_file: Path | str, key: str, file_may_be_null: bool = False) -> dict | None:
    rec = plan.extra.get(key)
    if rec is None:
        return None
    name_ok = isinstance(rec, dict) and (isinstance(rec.get("file"), str) or (file_may_be_null and rec.get("file") is None))
    if not (name_ok and isinstance(rec.get("sha256"), str)):
        raise FormatError(Path(plan_file), key, f'expected {{"file": path{" or null" if file_may_be_null else ""}, '
                                                '"sha256": hex digest}')
    return rec


def recorded_scene(plan: Plan, plan_file: Path | str) -> Path | None:
    """The scene file the plan names (checked against its digest), or None when it names none."""
    rec = _record(plan, plan_file, "scene")
    if rec is None:
        return None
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


def record_collision(plan: Plan, collision: CollisionModel) -> None:
    """Name the capsule model the plan is being made with."""
    plan.extra["collision"] = {"file": collision.source, "sha256": collision.sha256}


def planned_collision(plan: Plan, plan_file: Path | str, given: Path | str | None = None) -> CollisionModel:
    """The capsule model to move the plan with: `given` when it is the one the plan names (or the
    plan names none), else the one the plan names, checked against its digest. A plan naming none
    (made before plans named theirs) takes `given` or the packaged model."""
    rec = _record(plan, plan_file, "collision", file_may_be_null=True)
    if given is not None:
        cm = load_collision_model(given)
        if rec is not None and rec["sha256"] != cm.sha256:
            raise FormatError(Path(given), None, f"{plan_file} was made with another capsule model "
                              f"({rec['file'] or 'the packaged one'}): re-plan with this file, or leave out --collision")
        return cm
    if rec is None:
        return load_collision_model()
    if rec["file"] is not None and not Path(rec["file"]).is_file():
        raise FormatError(Path(plan_file), "collision.file", f"the capsule file the plan was made with, {rec['file']}, "
                                                              "is missing: pass it with --collision")
    cm = load_collision_model(rec["file"])
    if cm.sha256 != rec["sha256"]:
        what = rec["file"] or "the packaged capsule model (another ugrt version)"
        raise FormatError(Path(rec["file"] or plan_file), None if rec["file"] else "collision",
                          f"{what} changed after the plan was made (its sha256 differs from plan.json's "
                          "collision.sha256): re-plan")
    return cm
