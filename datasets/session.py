"""The session folder: what real hardware produces, read and written as typed data.

Readers validate as they read and name the file and field of anything wrong. The session
reader resolves every path inside the session folder and refuses anything else, so the
pipeline can never reach the sibling `truth/` folder.
"""

from __future__ import annotations

import datetime as _dt
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .io import (FormatError, as_float, as_pose, as_vector, atomic_write_bytes, atomic_write_json,
                 atomic_write_jsonl, get, jsonl_line_numbers, read_json, read_jsonl)
from .labels import read_label_names
from .png16 import decode_gray16

SESSION_SCHEMA = "ugrt.session/1"
MOUNTS = ("eye-in-hand", "eye-to-hand")


@dataclass
class StreamIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "brown_conrady"
    coeffs: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "model": self.model, "coeffs": list(map(float, self.coeffs))}

    @classmethod
    def from_json(cls, d: Any, path: Path, prefix: str) -> "StreamIntrinsics":
        w = int(as_float(get(d, "width", path, prefix), path, prefix + "width", positive=True))
        h = int(as_float(get(d, "height", path, prefix), path, prefix + "height", positive=True))
        vals = {k: as_float(get(d, k, path, prefix), path, prefix + k, positive=k in ("fx", "fy"))
                for k in ("fx", "fy", "cx", "cy")}
        coeffs = as_vector(d.get("coeffs", [0.0] * 5), path, prefix + "coeffs")
        if coeffs.shape[0] not in (4, 5, 8, 12, 14):
            raise FormatError(path, prefix + "coeffs", f"expected 4, 5, 8, 12 or 14 coefficients, got {coeffs.shape[0]}")
        model = d.get("model", "brown_conrady")
        if not isinstance(model, str):
            raise FormatError(path, prefix + "model", f"expected a camera model name (a string), got {model!r}")
        check_distortion_model(model, coeffs, path, prefix)
        return cls(w, h, model=model, coeffs=coeffs, **vals)


# Distortion models ugrt applies: OpenCV's (k1, k2, p1, p2, k3, ...), which is what RealSense calls
# brown_conrady and ROS plumb_bob. RealSense's inverse_brown_conrady (coefficients of the
# pixel -> ray direction) and modified_brown_conrady (tangential terms on the radially distorted
# point) are other maps: with all-zero coefficients (the D435i's colour stream reports
# inverse_brown_conrady with zeros) all of them are the plain pinhole, so only that case is taken.
BROWN_CONRADY_MODELS = ("brown_conrady", "plumb_bob", "opencv")
PINHOLE_ONLY_MODELS = ("none", "inverse_brown_conrady", "modified_brown_conrady")


def check_distortion_model(model: str, coeffs: np.ndarray, path: Path, prefix: str) -> None:
    if model in BROWN_CONRADY_MODELS:
        return
    if model in PINHOLE_ONLY_MODELS:
        if np.any(coeffs != 0):
            raise FormatError(path, prefix + "model", f"{model!r} with non-zero coefficients "
                              f"{[float(c) for c in coeffs]} is a distortion model ugrt does not implement "
                              f"(it applies {BROWN_CONRADY_MODELS}; {model!r} is accepted with zero coefficients only)")
        return
    raise FormatError(path, prefix + "model", f"unknown camera model {model!r}: expected one of "
                      f"{BROWN_CONRADY_MODELS + PINHOLE_ONLY_MODELS}")


@dataclass
class CameraIntrinsics:
    color: StreamIntrinsics
    depth: StreamIntrinsics
    T_color_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    aligned: bool = True  # depth registered to the colour image (same pixel grid)

    def to_json(self) -> dict:
        return {"color": self.color.to_json(), "depth": self.depth.to_json(),
                "T_color_depth": self.T_color_depth.tolist(), "aligned": self.aligned}

    @classmethod
    def from_json(cls, d: Any, path: Path) -> "CameraIntrinsics":
        return cls(color=StreamIntrinsics.from_json(get(d, "color", path), path, "color."),
                   depth=StreamIntrinsics.from_json(get(d, "depth", path), path, "depth."),
                   T_color_depth=as_pose(d.get("T_color_depth", np.eye(4).tolist()), path, "T_color_depth", 1.0),
                   aligned=_as_bool(d.get("aligned", True), path, "aligned"))


def _as_bool(value: Any, path: Path, field_name: str) -> bool:
    # bool("false") is True: a string here would silently mean the opposite of what it says
    if not isinstance(value, bool):
        raise FormatError(path, field_name, f"expected true or false (a JSON boolean), got {value!r}")
    return value


def aruco_dictionary_names() -> list[str]:
    """cv2.aruco's predefined dictionaries: the DICT_* constants. Other attributes (the class
    `Dictionary`, functions) pass `hasattr` but are no argument for getPredefinedDictionary."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


@dataclass
class BoardSpec:
    type: str = "charuco"  # "charuco" or "chessboard"
    squares: tuple[int, int] = (9, 6)
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"
    # Relative 1-sigma of the board's true scale against square_m (a certified target: 1e-4); None:
    # unknown, as for a paper print, and the calibration estimates it under a loose prior.
    print_scale_sigma: float | None = None

    def to_json(self) -> dict:
        d = {"type": self.type, "squares": list(self.squares), "square_m": self.square_m,
             "marker_m": self.marker_m, "dictionary": self.dictionary}
        if self.print_scale_sigma is not None:
            d["print_scale_sigma"] = self.print_scale_sigma
        return d

    @classmethod
    def from_json(cls, d: Any, path: Path) -> "BoardSpec":
        kind = str(get(d, "type", path))
        if kind not in ("charuco", "chessboard"):
            raise FormatError(path, "type", f"expected 'charuco' or 'chessboard', got {kind!r}")
        sq = as_vector(get(d, "squares", path), path, "squares", 2)
        if np.any(sq < 2) or np.any(sq != np.round(sq)):
            raise FormatError(path, "squares", f"expected two whole numbers >= 2, got {sq.tolist()}")
        mm = " (it looks like millimetres where metres are due)"
        square = as_float(get(d, "square_m", path), path, "square_m", lo=1e-3, hi=0.5, hint=mm)
        marker = as_float(d.get("marker_m", 0.7 * square), path, "marker_m", lo=1e-3, hi=0.5, hint=mm)
        if kind == "charuco" and marker >= square:
            raise FormatError(path, "marker_m", f"marker ({marker} m) must be smaller than the square ({square} m)")
        dictionary = d.get("dictionary", "DICT_5X5_100")
        names = aruco_dictionary_names()
        if kind == "charuco" and dictionary not in names:
            close = difflib.get_close_matches(str(dictionary), names, 1)
            raise FormatError(path, "dictionary", "expected the name of a predefined ArUco dictionary (cv2.aruco.DICT_*, "
                                                  f"such as 'DICT_5X5_100' or 'DICT_APRILTAG_36h11'), got {dictionary!r}"
                                                  + (f"; did you mean {close[0]!r}?" if close else ""))
        dictionary = str(dictionary)
        if kind == "charuco":
            # a ChArUco board puts a marker in every other square: the dictionary must hold that many
            n_dict = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
            n_markers = int(sq[0]) * int(sq[1]) // 2
            if n_markers > n_dict:
                raise FormatError(path, "squares", f"{int(sq[0])} x {int(sq[1])} squares need {n_markers} markers, "
                                                   f"more than {dictionary}'s {n_dict}")
        sigma = d.get("print_scale_sigma")
        if sigma is not None:
            sigma = as_float(sigma, path, "print_scale_sigma", lo=1e-6, hi=0.1,
                             hint=" (a fraction of the scale: 1e-4 is 0.01 %)")
        return cls(kind, (int(sq[0]), int(sq[1])), square, marker, dictionary, sigma)


@dataclass
class Station:
    """One calibration station: the arm's reported pose and the images taken there.

    `color` is the first colour frame; `extra_colors` are more frames taken with the arm still
    (in stations.jsonl, "color" is then a list): their corners merge, the arm's pose is one.
    """

    id: int
    joints_rad: np.ndarray | None
    T_base_flange: np.ndarray
    color: str
    depth: str | None = None
    extra_colors: tuple[str, ...] = ()

    @property
    def colors(self) -> tuple[str, ...]:
        return (self.color,) + tuple(self.extra_colors)

    def to_json(self) -> dict:
        d = {"id": self.id, "joints_rad": None if self.joints_rad is None else list(map(float, self.joints_rad)),
             "T_base_flange": self.T_base_flange.tolist(),
             "color": list(self.colors) if self.extra_colors else self.color}
        if self.depth:
            d["depth"] = self.depth
        return d


@dataclass
class ScanFrame:
    color: str
    depth: str
    t: float = 0.0


@dataclass
class ScanView:
    """One scan view: the arm's reported pose and a burst of RGBD frames."""

    id: int
    joints_rad: np.ndarray | None
    T_base_flange: np.ndarray
    frames: list[ScanFrame]
    partial: bool = False   # its burst was cut short by an interrupted capture (localize/capture.py)

    def to_json(self) -> dict:
        return {"id": self.id, "joints_rad": None if self.joints_rad is None else list(map(float, self.joints_rad)),
                "T_base_flange": self.T_base_flange.tolist(),
                "frames": [{"color": f.color, "depth": f.depth, "t": f.t} for f in self.frames],
                **({"partial": True} if self.partial else {})}


@dataclass
class SessionInfo:
    created: str
    robot: str = "RM65-6F"
    camera_model: str = "D435i"
    camera_serial: str = ""
    mount: str = "eye-in-hand"
    depth_units_m: float = 0.0001
    notes: str = ""

    def to_json(self) -> dict:
        return {"schema": SESSION_SCHEMA, "created": self.created, "robot": self.robot,
                "camera": {"model": self.camera_model, "serial": self.camera_serial},
                "mount": self.mount, "depth_units_m": self.depth_units_m, "notes": self.notes}

    @classmethod
    def from_json(cls, d: Any, path: Path) -> "SessionInfo":
        schema = get(d, "schema", path)
        if schema != SESSION_SCHEMA:
            raise FormatError(path, "schema", f"expected {SESSION_SCHEMA!r}, got {schema!r}")
        mount = str(d.get("mount", "eye-in-hand"))
        if mount not in MOUNTS:
            raise FormatError(path, "mount", f"expected one of {MOUNTS}, got {mount!r}")
        units = as_float(get(d, "depth_units_m", path), path, "depth_units_m", lo=1e-6, hi=0.01,
                         hint=" (depth units are metres per count, e.g. 0.0001 or 0.001)")
        cam = d.get("camera", {}) or {}
        return cls(created=str(get(d, "created", path)), robot=str(d.get("robot", "")),
                   camera_model=str(cam.get("model", "")), camera_serial=str(cam.get("serial", "")),
                   mount=mount, depth_units_m=units, notes=str(d.get("notes", "")))


@dataclass
class CTFiles:
    """Paths (absolute) of the planning CT and its optional companions."""

    volume: Path
    labels: Path | None = None
    labels_names: dict[int, str] | None = None
    targets: Path | None = None


@dataclass
class Session:
    root: Path
    info: SessionInfo
    intrinsics: CameraIntrinsics | None = None
    board: BoardSpec | None = None
    stations: list[Station] = field(default_factory=list)
    views: list[ScanView] = field(default_factory=list)
    ct: CTFiles | None = None
    _prefetched: dict = field(default_factory=dict, repr=False, compare=False)   # key -> Future

    def path(self, rel: str) -> Path:
        return resolve_inside(self.root, rel, self.root / "session.json", "path")

    def load_color(self, rel: str) -> np.ndarray:
        """BGR uint8 image, as OpenCV reads it."""
        return read_color(self.path(rel))

    def load_depth_m(self, rel: str) -> np.ndarray:
        """Depth in metres (float32), 0 where the camera gave no data."""
        return read_depth_png(self.path(rel), self.info.depth_units_m)

    def prefetch(self, key, future) -> None:
        """Hand a background job's result (a concurrent.futures Future) to whoever `take`s `key` first."""
        self._prefetched.setdefault(key, future)

    def take(self, key):
        """The Future `prefetch`ed under `key`, once (None when there is none)."""
        return self._prefetched.pop(key, None)


# ---- path safety -----------------------------------------------------------------------

def resolve_inside(root: Path, rel: str, source: Path, field_name: str) -> Path:
    """Resolve `rel` under `root`; refuse paths that leave the session (and so reach truth/)."""
    root = Path(root).resolve()
    p = (root / rel).resolve()
    if p != root and root not in p.parents:
        raise FormatError(source, field_name, f"path {rel!r} leaves the session folder {root}")
    return p


def _image_path(value: Any, root: Path, source: Path, field_name: str) -> str:
    """An image path of a jsonl row: a non-empty string that stays inside the session."""
    if not isinstance(value, str) or not value:
        got = "an empty string" if value == "" else repr(value)
        raise FormatError(source, field_name, f"expected an image path (a string), got {got}")
    resolve_inside(root, value, source, field_name)
    return value


# ---- images ----------------------------------------------------------------------------

def read_color(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FormatError(path, None, "image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FormatError(path, None, "not a readable image")
    return img


def read_depth_png(path: Path, depth_units_m: float, step: int = 1) -> np.ndarray:
    """Depth in metres (float32) of every `step`-th row and column, 0 where the camera gave no data."""
    if not path.is_file():
        raise FormatError(path, None, "depth file not found")
    data = path.read_bytes()
    raw = decode_gray16(data, step)
    if raw is None:
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        raw = raw if raw is None or raw.ndim != 2 else raw[::step, ::step]
    if raw is None:
        raise FormatError(path, None, "cannot be decoded as a PNG image (damaged or cut short?)")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise FormatError(path, None, "expected a single-channel 16-bit PNG depth image")
    return raw.astype(np.float32) * np.float32(depth_units_m)


def write_png(path: Path, img: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"could not encode {path}")
    return atomic_write_bytes(path, buf.tobytes())


def write_depth_png(path: Path, depth_m: np.ndarray, depth_units_m: float) -> Path:
    counts = np.round(np.nan_to_num(depth_m, nan=0.0) / depth_units_m)
    return write_png(path, np.clip(counts, 0, 65535).astype(np.uint16))


# ---- reading ---------------------------------------------------------------------------

def read_pose_list(rows: list[Any], path: Path, kind: str,
                    robot: str | None = None) -> list[tuple[int, np.ndarray | None, np.ndarray, dict]]:
    out, seen = [], set()
    for i, r in enumerate(rows):
        pre = f"{kind}[{i}]."
        v = as_float(get(r, "id", path, pre), path, pre + "id")   # refuses NaN, infinity, strings, booleans
        if v != round(v):   # int() would truncate 3.7 to 3: another station's id, or a silent duplicate
            raise FormatError(path, pre + "id", f"line {jsonl_line_numbers(path)[i]}: expected a whole number, got {v}")
        sid = int(v)
        if sid in seen:
            raise FormatError(path, pre + "id", f"duplicate id {sid}")
        seen.add(sid)
        q = r.get("joints_rad")
        joints = None if q is None else as_vector(q, path, pre + "joints_rad", 6)
        if joints is not None and np.any(np.abs(joints) > 2 * np.pi + 1e-6):
            raise FormatError(path, pre + "joints_rad", "values beyond 2 pi: they look like degrees where radians are due")
        T = as_pose(get(r, "T_base_flange", path, pre), path, pre + "T_base_flange")
        if robot is not None:
            # joints and pose that disagree far beyond the arm's 0.05 mm repeatability: one of
            # them is wrong (units, joint order, a stale line), and nothing downstream could tell
            from .session_check import READ_FK_TOLERANCE_M, READ_FK_TOLERANCE_RAD, check_fk

            check_fk(robot, joints, T, path, f"{kind}[{sid}].T_base_flange",
                     READ_FK_TOLERANCE_M, READ_FK_TOLERANCE_RAD)
        out.append((sid, joints, T, r))
    return out


def read_session(root: Path | str) -> Session:
    root = Path(root)
    info_path = root / "session.json"
    if not root.is_dir():
        raise FormatError(root, None, "session folder not found")
    info = SessionInfo.from_json(read_json(info_path), info_path)
    s = Session(root=root, info=info)

    ip = root / "camera" / "intrinsics.json"
    if ip.exists():
        s.intrinsics = CameraIntrinsics.from_json(read_json(ip), ip)

    bp = root / "calib" / "board.json"
    if bp.exists():
        s.board = BoardSpec.from_json(read_json(bp), bp)
    sp = root / "calib" / "stations.jsonl"
    if sp.exists():
        for sid, q, T, r in read_pose_list(read_jsonl(sp), sp, "stations", info.robot):
            colors = get(r, "color", sp, f"stations[{sid}].")
            if isinstance(colors, str):
                colors = [colors]
            if not isinstance(colors, list) or not colors or not all(isinstance(c, str) and c for c in colors):
                raise FormatError(sp, f"stations[{sid}].color", "expected an image path or a non-empty list of image paths")
            for c in colors:
                resolve_inside(root, c, sp, f"stations[{sid}].color")
            depth = r.get("depth")
            if depth is not None:   # optional; when given, a path like the colour's
                _image_path(depth, root, sp, f"stations[{sid}].depth")
            s.stations.append(Station(sid, q, T, colors[0], depth, tuple(colors[1:])))
        if s.board is None:
            raise FormatError(bp, None, "calib/stations.jsonl is present but calib/board.json is missing")

    vp = root / "scan" / "views.jsonl"
    if vp.exists():
        for vid, q, T, r in read_pose_list(read_jsonl(vp), vp, "views", info.robot):
            frames_raw = get(r, "frames", vp, f"views[{vid}].")
            if not isinstance(frames_raw, list) or not frames_raw:
                raise FormatError(vp, f"views[{vid}].frames", "expected a non-empty list of frames")
            frames = []
            for k, f in enumerate(frames_raw):
                pre = f"views[{vid}].frames[{k}]."
                # no str(): it would turn 5 or a list into a file name that is then "not found"
                c = _image_path(get(f, "color", vp, pre), root, vp, pre + "color")
                d = _image_path(get(f, "depth", vp, pre), root, vp, pre + "depth")
                frames.append(ScanFrame(c, d, as_float(f.get("t", 0.0), vp, pre + "t",
                                                        hint=" (seconds)")))
            s.views.append(ScanView(vid, q, T, frames, _as_bool(r.get("partial", False), vp, f"views[{vid}].partial")))

    s.ct = find_ct(root / "ct")
    if (s.stations or s.views) and s.intrinsics is None:
        raise FormatError(ip, None, "camera/intrinsics.json is required when the session has images")
    return s


CT_VOLUME_NAMES = ("ct.nii.gz", "ct.nii", "ct.nrrd", "ct.nhdr", "ct.mha", "ct.mhd", "dicom")
CT_TARGETS_NAMES = ("targets.mrk.json", "targets.fcsv")   # the first found is the session's skin targets
_NOT_DICOM = (".json", ".nii", ".gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".raw", ".fcsv")


def _holds_dicom(folder: Path, n_check: int = 4) -> bool:
    """DICOM files in `folder`: a .dcm name, or "DICM" at byte 128 of one of the first few other
    files (scanner exports name slices without a suffix)."""
    if any(folder.glob("*.dcm")):
        return True
    checked = 0
    for f in sorted(folder.iterdir()):
        if checked >= n_check:
            break
        if not f.is_file() or f.name.lower().endswith(_NOT_DICOM):
            continue
        checked += 1
        with open(f, "rb") as fh:
            head = fh.read(132)
        if head[128:132] == b"DICM":
            return True
    return False


def find_ct(ct_dir: Path) -> CTFiles | None:
    if not ct_dir.is_dir():
        return None
    volume = next((ct_dir / n for n in CT_VOLUME_NAMES if (ct_dir / n).exists()), None)
    if volume is None and _holds_dicom(ct_dir):
        volume = ct_dir
    if volume is None:
        raise FormatError(ct_dir, None, f"no CT volume: expected one of {CT_VOLUME_NAMES}, "
                                        "or the DICOM files of one series in this folder")
    labels = next((ct_dir / n for n in ("labels.nii.gz", "labels.nii", "labels.nrrd", "labels.seg.nrrd", "labels.nhdr",
                                       "labels.mha", "labels.mhd")
                   if (ct_dir / n).exists()), None)
    lj = ct_dir / "labels.json"
    names = read_label_names(lj) if lj.exists() else None
    targets = next((ct_dir / n for n in CT_TARGETS_NAMES if (ct_dir / n).exists()), None)
    if labels is None or targets is None:
        # a planning system's export: the DICOM CT with its RT structure set (body, tumour, markers)
        rt, marks = _rtstruct_beside(ct_dir, volume)
        labels = labels or rt
        targets = targets or (rt if marks else None)
    return CTFiles(volume, labels, names, targets)


def targets_beside(volume: Path) -> Path | None:
    """The skin targets `find_ct` would pair with this CT: in the folder holding it (a DICOM series
    folder holds them itself, unless it is a session's ct/dicom/), or None.

    `ugrt ct extract` takes them so that the cache entry it fills is the one the session's
    localisation looks up (the targets are part of the key)."""
    v = Path(volume)
    folder = v if v.is_dir() and v.name != "dicom" else v.parent
    found = next((folder / n for n in CT_TARGETS_NAMES if (folder / n).exists()), None)
    if found is None:
        rt, marks = _rtstruct_beside(folder, v)
        return rt if marks else None
    return found


def _rtstruct_beside(folder: Path, volume: Path) -> tuple[Path | None, bool]:
    """The RT structure set in the CT's folder or its DICOM series folder, and whether it marks skin
    targets (datasets/rtstruct.py)."""
    from .rtstruct import find_rtstruct

    for f in dict.fromkeys([folder, volume if volume.is_dir() else folder]):
        rt, marks = find_rtstruct(f)
        if rt is not None:
            return rt, marks
    return None, False


# ---- writing ---------------------------------------------------------------------------

def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def write_session_info(root: Path, info: SessionInfo) -> None:
    atomic_write_json(Path(root) / "session.json", info.to_json())


def write_intrinsics(root: Path, intr: CameraIntrinsics) -> None:
    atomic_write_json(Path(root) / "camera" / "intrinsics.json", intr.to_json())


def write_board(root: Path, board: BoardSpec) -> None:
    atomic_write_json(Path(root) / "calib" / "board.json", board.to_json())


def write_stations(root: Path, stations: list[Station]) -> None:
    atomic_write_jsonl(Path(root) / "calib" / "stations.jsonl", [s.to_json() for s in stations])


def write_views(root: Path, views: list[ScanView]) -> None:
    atomic_write_jsonl(Path(root) / "scan" / "views.jsonl", [v.to_json() for v in views])


def append_jsonl(path: Path, row: dict) -> None:
    """Append one line and flush it to disk: capture writes each station as it is taken."""
    import json
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())
