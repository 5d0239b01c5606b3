"""Deep validation of a session folder (real or synthetic), for `ugrt phantom check`.

`read_session` already validates every JSON file and field; this also opens every referenced
image (size against the intrinsics, depth as 16-bit), checks that the reported flange poses
agree with the arm's forward kinematics of the reported joints (a mismatch means the joints
or the poses are in the wrong units or order), and reads the CT, its labels (same grid) and
the target markups. Every failure is a FormatError naming the file and field.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..robot.kinematics import MODELS, fk
from ..robot.transforms import pose_error
from .io import FormatError
from .markups import read_markups
from .session import read_session

FK_TOLERANCE_M = 1e-3
FK_TOLERANCE_RAD = np.radians(0.1)
# read_session's own check (every command): far above the arm's 0.05 mm repeatability and any
# encoder noise, so only a reading that is plainly wrong stops a calibration or a localisation
READ_FK_TOLERANCE_M = 3e-3
READ_FK_TOLERANCE_RAD = np.radians(0.5)


def check_image_size(img: np.ndarray, path: Path, size: tuple[int, int], intrinsics_path: Path | str = "intrinsics") -> None:
    """Refuse an image whose size is not the intrinsics' width x height (they belong to another stream)."""
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise FormatError(path, None, f"image is {img.shape[1]}x{img.shape[0]}, {intrinsics_path} says "
                                      f"{size[0]}x{size[1]}")


def _check_image(path: Path, size: tuple[int, int], depth: bool, intrinsics_path: Path | str = "intrinsics") -> bool:
    """Refuse an unreadable image or one of the wrong kind or size; for depth, whether it holds any data."""
    if not path.is_file():
        raise FormatError(path, None, "image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(path, None, "not a readable image")
    if depth and (img.ndim != 2 or img.dtype != np.uint16):
        raise FormatError(path, None, "expected a single-channel 16-bit PNG depth image")
    check_image_size(img, path, size, intrinsics_path)
    return bool(np.any(img)) if depth else True


def check_fk(robot: str, joints, T, source: Path, field: str, tol_m: float = FK_TOLERANCE_M,
             tol_rad: float = FK_TOLERANCE_RAD) -> None:
    model = MODELS.get(robot)
    if model is None or joints is None:
        return
    rot, pos = pose_error(fk(model, joints), T)
    if pos > tol_m or rot > tol_rad:
        raise FormatError(source, field, f"T_base_flange differs from the forward kinematics of joints_rad by "
                          f"{pos * 1000:.2f} mm / {np.degrees(rot):.3f} deg, more than {tol_m * 1000:g} mm / "
                          f"{np.degrees(tol_rad):g} deg (units or joint order wrong, or a tool frame "
                          "set on the controller? the pose must be the flange's)")



def check_session(root: Path | str) -> dict[str, object]:
    root = Path(root)
    s = read_session(root)
    summary: dict[str, object] = {"schema": "ugrt.session/1", "robot": s.info.robot, "mount": s.info.mount,
                                  "depth_units_m": s.info.depth_units_m}
    if s.intrinsics is not None:
        c = s.intrinsics.color
        size = (c.width, c.height)
        dsize = size if s.intrinsics.aligned else (s.intrinsics.depth.width, s.intrinsics.depth.height)
        summary["color"] = f"{c.width}x{c.height} fx {c.fx:.1f}"
    sp = root / "calib" / "stations.jsonl"
    ip = root / "camera" / "intrinsics.json"
    empty: list[str] = []   # depth images that are all 0 (no data): a camera that delivered nothing
    for st in s.stations:
        for c_rel in st.colors:
            _check_image(s.path(c_rel), size, False, ip)
        if st.depth and not _check_image(s.path(st.depth), dsize, True, ip):
            empty.append(st.depth)
        check_fk(s.info.robot, st.joints_rad, st.T_base_flange, sp, f"stations[{st.id}].T_base_flange")
    summary["stations"] = len(s.stations)
    vp = root / "scan" / "views.jsonl"
    n_frames = 0
    for v in s.views:
        has_depth = False
        for f in v.frames:
            _check_image(s.path(f.color), size, False, ip)
            if _check_image(s.path(f.depth), dsize, True, ip):
                has_depth = True
            else:
                empty.append(f.depth)
            n_frames += 1
        if not has_depth:   # the registration could make no cloud of this view
            raise FormatError(s.path(v.frames[0].depth), None, f"every depth image of scan view {v.id} is all zeros "
                              "(no depth data): the camera delivered no depth, or the images were written wrongly")
        check_fk(s.info.robot, v.joints_rad, v.T_base_flange, vp, f"views[{v.id}].T_base_flange")
    summary["views"] = len(s.views)
    summary["frames"] = n_frames
    if empty:   # a dropped frame of a burst is survivable (fusion takes the others), but say so
        summary["empty depth images"] = f"{len(empty)}: " + ", ".join(empty[:5]) + (" ..." if len(empty) > 5 else "")
    if s.ct is not None:
        # the pipeline's own readers: the check refuses what localisation refuses, and no more (a
        # label map on another grid is resampled onto the CT's, an oblique CT is read as it is)
        from ..registration.ct_io import read_labels, read_volume

        ct = read_volume(s.ct.volume)
        nz, ny, nx = ct.array.shape
        summary["ct"] = f"{nx}x{ny}x{nz} @ " + "x".join(f"{v * 1000:.2f}" for v in ct.spacing_m) + " mm"
        if s.ct.labels is not None:
            lab = read_labels(s.ct.labels, s.ct.labels_names, reference=ct)
            summary["labels"] = ", ".join(f"{k}:{v}" for k, v in sorted(lab.names.items()))
        if s.ct.targets is not None:
            summary["targets"] = len(read_markups(s.ct.targets))
    return summary
