"""RealSense recordings without a camera, and recordings into sessions.

`RecordingWriter` builds a `rs.software_device` with a depth (Z16) and a colour (RGB8) sensor
carrying the given intrinsics, extrinsics and depth units, wraps it in `rs.recorder` and injects
frames: the file it writes is the same `.db3` a D435i recording is, and plays back through
`RealSenseCamera`. pyrealsense2 2.59 writes only `.db3` (ROS 2 storage); it still reads `.bag`.

A recording holds frames but no arm poses, so a scan recording travels with a sidecar
`NAME.poses.jsonl` (one line a view: id, joints_rad, T_base_flange, frames), which
`session_to_recording` writes and `import_recording` reads.
"""

from __future__ import annotations

import contextlib
import gc
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..datasets.io import DIR_MODE, FormatError, as_float, atomic_write_bytes, atomic_write_jsonl, read_json, read_jsonl
from ..datasets.session import CameraIntrinsics, Session, SessionInfo, read_session
from .realsense import (CameraConfig, CameraError, EndOfRecording, RGBDFrame, RealSenseCamera, T_to_extrinsics,
                        _rs, check_recording_path, rs_intrinsics)

DEFAULT_SERIAL = "000000000000"
DEFAULT_NAME = "Intel RealSense D435I"


def poses_path_for(recording: Path | str) -> Path:
    p = Path(recording)
    return p.with_name(p.stem + ".poses.jsonl")


class RecordingWriter:
    """Write RGBD frames to a RealSense recording; the file appears (renamed) only when closed cleanly."""

    def __init__(self, path: Path | str, intrinsics: CameraIntrinsics, depth_units_m: float = 0.0001,
                 fps: int = 30, serial: str = DEFAULT_SERIAL, name: str = DEFAULT_NAME):
        self.path = Path(path)
        if self.path.suffix != ".db3":
            raise FormatError(self.path, None, "pyrealsense2 2.59 writes recordings only as .db3 files")
        rs = _rs()
        self._rs = rs
        self.depth_units_m = float(depth_units_m)
        self.fps = int(fps)
        self.n = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.stem}.tmp.", suffix=".db3")
        os.close(fd)
        os.unlink(tmp)  # the recorder creates the database itself
        self._tmp = Path(tmp)

        c, d = intrinsics.color, intrinsics.depth
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, name)
        dev.register_info(rs.camera_info.serial_number, serial)
        depth_sensor = dev.add_sensor("Stereo Module")
        color_sensor = dev.add_sensor("RGB Camera")
        self._depth_profile = depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, d, rs.format.z16, 2), True)
        self._color_profile = color_sensor.add_video_stream(self._stream(rs.stream.color, 1, c, rs.format.rgb8, 3), True)
        T_color_depth = np.eye(4) if intrinsics.aligned else intrinsics.T_color_depth
        self._depth_profile.register_extrinsics_to(self._color_profile, T_to_extrinsics(rs, T_color_depth))
        depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_units_m)
        self._recorder = rs.recorder(str(self._tmp), dev)
        self._dev, self._sensors = dev, (depth_sensor, color_sensor)
        depth_sensor.open(self._depth_profile)
        color_sensor.open(self._color_profile)
        depth_sensor.start(lambda f: None)
        color_sensor.start(lambda f: None)
        self._size = ((d.height, d.width), (c.height, c.width))

    def _stream(self, kind, uid, intr, fmt, bpp):
        rs = self._rs
        s = rs.video_stream()
        s.type, s.index, s.uid = kind, 0, uid
        s.width, s.height, s.fps, s.bpp, s.fmt = int(intr.width), int(intr.height), self.fps, bpp, fmt
        s.intrinsics = rs_intrinsics(rs, intr)
        return s

    def _frame(self, pixels: np.ndarray, bpp: int, profile, t_ms: float):
        rs = self._rs
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(pixels)
        f.bpp, f.stride = bpp, bpp * pixels.shape[1]
        f.timestamp, f.domain, f.frame_number = t_ms, rs.timestamp_domain.hardware_clock, self.n
        f.profile = profile.as_video_stream_profile()
        return f

    def write(self, color_bgr: np.ndarray, depth_counts: np.ndarray, timestamp_s: float | None = None) -> None:
        """One frame pair: colour BGR uint8, depth uint16 counts of `depth_units_m`."""
        (dh, dw), (ch, cw) = self._size
        if depth_counts.shape != (dh, dw) or depth_counts.dtype != np.uint16:
            raise ValueError(f"depth must be uint16 of shape {(dh, dw)}, got {depth_counts.dtype} {depth_counts.shape}")
        if color_bgr.shape != (ch, cw, 3) or color_bgr.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 of shape {(ch, cw, 3)}, got {color_bgr.dtype} {color_bgr.shape}")
        t_ms = (self.n * 1000.0 / self.fps) if timestamp_s is None else float(timestamp_s) * 1000.0
        depth_sensor, color_sensor = self._sensors
        fd = self._frame(depth_counts, 2, self._depth_profile, t_ms)
        fd.depth_units = self.depth_units_m
        depth_sensor.on_video_frame(fd)
        color_sensor.on_video_frame(self._frame(np.ascontiguousarray(color_bgr[..., ::-1]), 3, self._color_profile, t_ms))
        self.n += 1

    def write_frame(self, frame: RGBDFrame) -> None:
        counts = frame.depth_counts
        if abs(frame.depth_units_m - self.depth_units_m) > 1e-12:
            counts = np.clip(np.round(frame.depth_m / self.depth_units_m), 0, 65535).astype(np.uint16)
        self.write(frame.color_bgr, counts, frame.timestamp_s)

    def _release(self) -> None:
        # The recorder finishes its database only when the last reference to it goes.
        for s in getattr(self, "_sensors", ()):
            for step in (s.stop, s.close):
                try:
                    step()
                except RuntimeError:
                    pass
        self._sensors = ()
        self._recorder = self._dev = self._depth_profile = self._color_profile = None
        gc.collect()

    def close(self) -> Path:
        self._release()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._release()
        for p in self._tmp.parent.glob(self._tmp.name + "*"):
            p.unlink()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_recording(path: Path | str, frames: Iterable[RGBDFrame], intrinsics: CameraIntrinsics,
                    depth_units_m: float = 0.0001, fps: int = 30, serial: str = DEFAULT_SERIAL) -> Path:
    with RecordingWriter(path, intrinsics, depth_units_m, fps, serial) as w:
        for f in frames:
            w.write_frame(f)
    return Path(path)


# ---- sessions <-> recordings ----------------------------------------------------------

@dataclass
class PoseLine:
    """A view's arm pose as the sidecar carries it; `frames` of the recording belong to it."""

    id: int
    joints_rad: np.ndarray | None
    T_base_flange: np.ndarray
    frames: int

    def to_json(self) -> dict:
        return {"id": self.id, "joints_rad": None if self.joints_rad is None else list(map(float, self.joints_rad)),
                "T_base_flange": self.T_base_flange.tolist(), "frames": self.frames}


def read_poses(path: Path | str, robot: str | None = None) -> list[PoseLine]:
    """The sidecar, checked as read_session checks scan/views.jsonl (whole, unique ids; radians;
    with `robot`, joints that give the reported pose through the arm's forward kinematics and lie
    within its joint limits), so that an import refuses it before writing anything."""
    from ..datasets.session import read_pose_list
    from ..robot.kinematics import MODELS

    path = Path(path)
    rows = read_jsonl(path)
    if not rows:
        raise FormatError(path, None, "no poses: expected one line a view")
    model = MODELS.get(robot) if robot else None
    out = []
    for i, (vid, q, T, r) in enumerate(read_pose_list(rows, path, "views", robot)):
        pre = f"views[{i}]."   # as read_session names the lines of scan/views.jsonl
        if q is not None and model is not None and not model.within_limits(q):
            raise FormatError(path, pre + "joints_rad", f"{np.degrees(q).round(2).tolist()} deg is outside the "
                              f"{model.name} joint limits: not a pose this arm can report")
        n = as_float(r.get("frames", 0), path, pre + "frames", lo=0)
        if n != round(n):   # int() would truncate 2.5 frames to 2 and shift every later view's burst
            raise FormatError(path, pre + "frames", f"expected a whole number of frames, got {n}")
        out.append(PoseLine(id=vid, joints_rad=q, T_base_flange=T, frames=int(n)))
    return out


def session_to_recording(session_dir: Path | str, path: Path | str, part: str = "scan",
                         fps: int = 30) -> tuple[Path, Path]:
    """Write a session's scan bursts (view after view) or calibration images (station after
    station; no depth becomes zeros) to `path`, and their poses to the sidecar."""
    s: Session = read_session(session_dir)
    if part == "scan":
        items = [(v.id, v.joints_rad, v.T_base_flange, [(f.color, f.depth) for f in v.frames]) for v in s.views]
    elif part == "calib":
        items = [(st.id, st.joints_rad, st.T_base_flange, [(c, st.depth) for c in st.colors]) for st in s.stations]
    else:
        raise ValueError(f"part must be 'scan' or 'calib', not {part!r}")
    if not items:
        raise FormatError(Path(session_dir), None, f"the session has no {part} images to record")
    units = s.info.depth_units_m
    serial = s.info.camera_serial or DEFAULT_SERIAL
    with RecordingWriter(path, s.intrinsics, units, fps, serial) as w:
        for _, _, _, frames in items:
            for color_rel, depth_rel in frames:
                color = s.load_color(color_rel)
                if depth_rel:
                    counts = np.round(s.load_depth_m(depth_rel) / units).astype(np.uint16)
                else:
                    counts = np.zeros((s.intrinsics.depth.height, s.intrinsics.depth.width), np.uint16)
                w.write(color, counts)
    poses = poses_path_for(path)
    atomic_write_jsonl(poses, [PoseLine(i, q, T, len(fr)).to_json() for i, q, T, fr in items])
    return Path(path), poses


@contextlib.contextmanager
def _all_or_nothing(session_dir: Path) -> Iterator[Path]:
    """Where an import writes: it lands whole or not at all.

    Unlike `scan capture` (an interrupted capture keeps every finished view, to resume), an
    import can simply be run again, and half a session would pass as a whole one that a re-import
    then refuses. A new folder is filled as a hidden sibling and renamed on success; in an existing
    one (calibration only) every file the import added is removed again, the changed ones restored.
    """
    if not session_dir.exists():
        session_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=session_dir.parent, prefix=f".{session_dir.name}.import."))
        try:
            yield tmp
            os.chmod(tmp, DIR_MODE)   # mkdtemp's 0700, not what mkdir would give
            os.rename(tmp, session_dir)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return
    files = {p for p in session_dir.rglob("*") if p.is_file()}
    dirs = {p for p in session_dir.rglob("*") if p.is_dir()}
    # what an import may overwrite: the JSON files, and frames a session without views.jsonl may hold
    scan = session_dir / "scan"
    saved = {p: p.read_bytes() for p in files if p.suffix in (".json", ".jsonl") or scan in p.parents}
    try:
        yield session_dir
    except BaseException:
        for p in sorted(session_dir.rglob("*"), reverse=True):   # files before their folders
            if p.is_file() and p not in files:
                p.unlink()
            elif p.is_dir() and p not in dirs and not any(p.iterdir()):
                p.rmdir()
        for p, data in saved.items():
            if not p.exists() or p.read_bytes() != data:
                atomic_write_bytes(p, data)
        raise


@dataclass
class ImportResult:
    session: Session
    frames_left: bool   # the recording holds more frames than the poses asked for (not imported)


def import_recording(path: Path | str, session_dir: Path | str, poses: Path | str | None = None,
                     frames_per_view: int | None = None, progress=None) -> ImportResult:
    """Read a scan recording into `session_dir` (scan/views.jsonl and its frames).

    The arm poses come from `poses` (default: the recording's sidecar NAME.poses.jsonl). Each
    pose line takes its `frames` count of consecutive frames, or `frames_per_view` when given.
    """
    from .capture import DEFAULT_ROBOT, SessionWriter  # capture owns the on-disk layout of captured data

    path = check_recording_path(Path(path))
    poses_file = Path(poses) if poses else poses_path_for(path)
    if not poses_file.is_file():
        raise FormatError(poses_file, None, "pose file not found: a recording holds no arm poses; pass --poses "
                          "FILE (one JSON line a view: id, joints_rad, T_base_flange, frames)")
    session_dir = Path(session_dir)
    info_path = session_dir / "session.json"
    # the arm the poses are checked against: the existing session's, or the one a new session records
    robot = SessionInfo.from_json(read_json(info_path), info_path).robot if info_path.is_file() else DEFAULT_ROBOT
    lines = read_poses(poses_file, robot)   # refused whole before anything is written
    counts = [frames_per_view or pl.frames for pl in lines]
    if any(n < 1 for n in counts):
        raise FormatError(poses_file, "frames", "every view needs a frame count >= 1 (or pass --frames-per-view)")
    with _all_or_nothing(session_dir) as root, RealSenseCamera(recording=path, config=CameraConfig(timeout_s=2.0)) as cam:
        writer = SessionWriter.open(root, cam, robot=robot, notes=f"imported from {path.name}")
        done = writer.existing_scan_ids()
        if done:
            raise CameraError(f"{session_dir} already holds scan views {sorted(done)}: import into a new session folder")
        for pl, n in zip(lines, counts):
            try:
                frames = cam.grab_burst(n)
            except EndOfRecording as e:
                said = str(e).removeprefix(f"{path}: ")   # FormatError names the file itself
                raise FormatError(path, None, f"{said}; {poses_file.name} asks for {sum(counts)}") from None
            with writer.scan_view(pl.id, pl.joints_rad, pl.T_base_flange, {"imported_from": path.name}) as view:
                for f in frames:
                    view.add(f)
            if progress:
                progress(pl.id)
        try:
            cam.grab()
            frames_left = True
        except EndOfRecording:
            frames_left = False
        session = read_session(root)   # what the import wrote reads back whole, or it is undone with the rest
    return ImportResult(session, frames_left)
