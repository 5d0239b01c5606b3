"""3D Slicer point markups: `.mrk.json` (schema markups-schema-v1.0.3) and legacy `.fcsv`.

Slicer stores control points in millimetres (the schema also allows micrometres: `coordinateUnits`
"mm" or "um", or a DICOM code triplet such as ["mm", "UCUM", "millimeter"]); `coordinateSystem` is
LPS (current Slicer) or RAS (older files and .fcsv without a header saying otherwise). Points come
back in metres, LPS. Only point lists give targets; points whose positionStatus is not "defined"
(skipped, preview, undefined) are left out. Target names must be unique: a plan and its evaluation
refer to targets by name.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import _JSON_TYPES, FormatError, as_vector, atomic_write_json, get, read_json

UNITS_M = {"mm": 1e-3, "um": 1e-6}   # the schema's units (UCUM codes), in metres
POINT_LIST_TYPES = ("Fiducial",)   # Slicer's point list (the schema's only point type, Slicer 5 too)
MARKUPS_SCHEMA = "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#"


@dataclass
class Markup:
    name: str
    lps_m: np.ndarray
    description: str = ""


def write_mrk_json(path: Path | str, points: list[Markup], list_name: str = "targets") -> None:
    cps = [{"id": str(i + 1), "label": p.name, "description": p.description, "associatedNodeID": "",
            "position": (np.asarray(p.lps_m) * 1000.0).tolist(),
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
           for i, p in enumerate(points)]
    doc = {"@schema": MARKUPS_SCHEMA,
           # the list's name goes inside the markup: Slicer ignores one at the top level
           "markups": [{"type": "Fiducial", "name": list_name, "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
                        "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
                        "measurements": [], "display": {"visibility": True, "opacity": 1.0}}]}
    atomic_write_json(path, doc)


def read_markups(path: Path | str) -> list[Markup]:
    path = Path(path)
    if path.suffix == ".fcsv":
        return _read_fcsv(path)
    if path.suffix.lower() == ".dcm":
        return _read_rtstruct_points(path)
    doc = read_json(path)
    out: list[Markup] = []
    where: list[str] = []   # each point's label field, for messages
    lists = get(doc, "markups", path)
    if not isinstance(lists, list):
        raise FormatError(path, "markups", f"expected a list of markups, got {_kind(lists)}")
    for m_i, m in enumerate(lists):
        if not isinstance(m, dict):
            raise FormatError(path, f"markups[{m_i}]", f"expected a JSON object (a markup), got {_kind(m)}")
        system = str(m.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise FormatError(path, f"markups[{m_i}].coordinateSystem", f"expected LPS or RAS, got {system!r}")
        to_m = _units_m(m.get("coordinateUnits", "mm"), path, f"markups[{m_i}].coordinateUnits")
        mtype = str(m.get("type", "Fiducial"))
        if mtype not in POINT_LIST_TYPES:
            # a line's, curve's or ROI's control points are its shape, not skin targets
            raise FormatError(path, f"markups[{m_i}].type",
                              f"expected a point list ({', '.join(POINT_LIST_TYPES)}), got {mtype!r}")
        flip = np.array([-1.0, -1.0, 1.0]) if system == "RAS" else np.ones(3)
        points = m.get("controlPoints", [])
        if not isinstance(points, list):
            raise FormatError(path, f"markups[{m_i}].controlPoints", f"expected a list of control points, got "
                                                                     f"{_kind(points)}")
        for c_i, cp in enumerate(points):
            if not isinstance(cp, dict):
                raise FormatError(path, f"markups[{m_i}].controlPoints[{c_i}]",
                                  f"expected a JSON object (a control point), got {_kind(cp)}")
            if str(cp.get("positionStatus", "defined")) != "defined":
                continue   # skipped or never placed: Slicer writes "position": "" (or a stale one)
            field = f"markups[{m_i}].controlPoints[{c_i}].position"
            pos = _position(get(cp, "position", path, f"markups[{m_i}].controlPoints[{c_i}]."), path, field)
            label = cp.get("label")   # absent or null: Slicer's own default name
            out.append(Markup(str(label) if label not in (None, "") else f"P{c_i + 1}", pos * flip * to_m,
                              str(cp.get("description") or "")))
            where.append(f"markups[{m_i}].controlPoints[{c_i}].label")
    if not out:
        raise FormatError(path, "markups", "no control points")
    _unique_names(out, where, path)
    return out


def _units_m(value, path: Path, field: str) -> float:
    """Metres per coordinate unit: "mm" or "um", alone or as the code of a [code, "UCUM", meaning] triplet."""
    code = value
    if isinstance(value, list) and len(value) == 3 and all(isinstance(v, str) for v in value) and value[1] == "UCUM":
        code = value[0]   # the meaning is for people: the code says the unit
    if not isinstance(code, str) or code not in UNITS_M:
        raise FormatError(path, field, f"expected 'mm' or 'um', or a [code, scheme, meaning] triplet such as "
                                       f"['mm', 'UCUM', 'millimeter'], got {value!r}")
    return UNITS_M[code]


def _position(value, path: Path, field: str) -> np.ndarray:
    # the schema's items are numbers: as_vector alone would turn "1" (a string) into 1.0
    if isinstance(value, list) and any(isinstance(v, (str, bool)) for v in value):
        raise FormatError(path, field, f"expected 3 numbers, got {value!r}")
    return as_vector(value, path, field, 3)


def _unique_names(points: list[Markup], where: list[str], path: Path) -> None:
    """A plan and an evaluation refer to targets by name: two with one name cannot both be meant."""
    first: dict[str, str] = {}
    for p, w in zip(points, where):
        if p.name in first:
            raise FormatError(path, w, f"target name {p.name!r} is used twice (first at {first[p.name]}); "
                                       "each target needs its own name")
        first[p.name] = w


def _read_rtstruct_points(path: Path) -> list[Markup]:
    """A DICOM RT structure set's point ROIs (markers, else untyped points) as targets."""
    from .rtstruct import point_targets, read_rtstruct

    rt = read_rtstruct(path)
    out = [Markup(name, p) for name, p in point_targets(rt)]
    if not out:
        points = [f"{r.name} ({r.interpreted_type})" for r in rt.rois if r.points]
        found = (f"its point ROIs are {', '.join(points)}, not markers (an isocentre lies inside the body)"
                 if points else "it holds no POINT contour")
        raise FormatError(path, "ROIContourSequence", f"no skin target: {found}; mark the skin points as ROIs of "
                                                      "type MARKER, or give them as 3D Slicer markups with --targets")
    _unique_names(out, [f"ROI {m.name}" for m in out], path)
    return out


def _kind(value) -> str:
    """A JSON value's kind, for "expected ..., got a number" messages."""
    return "an object" if isinstance(value, dict) else _JSON_TYPES.get(type(value), type(value).__name__)


FCSV_SYSTEMS = {"0": "RAS", "1": "LPS", "RAS": "RAS", "LPS": "LPS"}   # Slicer's codes; 2 is IJK (voxel indices)
FCSV_COLUMNS = ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID"]
# Slicer 5 writes each point's position status after the named columns, unnamed in `# columns`:
# 0 undefined, 1 preview, 2 defined, 3 missing (a point the planner skipped)
FCSV_STATUS = {"0": "undefined", "1": "preview", "2": "defined", "3": "missing"}


def _read_fcsv(path: Path) -> list[Markup]:
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    system, columns, out, where = "RAS", None, [], []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if line.startswith("#"):
            body = line[1:].strip()
            if body.startswith("CoordinateSystem"):
                value = body.split("=", 1)[1].strip().upper()
                if value not in FCSV_SYSTEMS:
                    raise FormatError(path, f"line {n}: CoordinateSystem",
                                      f"expected RAS, LPS, 0 (RAS) or 1 (LPS), got {value!r}")
                system = FCSV_SYSTEMS[value]
            elif body.startswith("columns"):
                columns = [c.strip() for c in body.split("=", 1)[1].split(",")]
            continue
        if not line.strip():
            continue
        cells = next(csv.reader([line]))   # Slicer quotes labels and descriptions holding commas
        cols = columns or FCSV_COLUMNS
        row = dict(zip(cols, cells))
        if cols == FCSV_COLUMNS and len(cells) > len(cols):
            status = cells[len(cols)].strip()
            if status not in FCSV_STATUS:
                raise FormatError(path, f"line {n}: field {len(cols) + 1} (position status)",
                                  f"expected 0 (undefined), 1 (preview), 2 (defined) or 3 (missing), got {status!r}")
            if FCSV_STATUS[status] != "defined":
                continue
        try:
            p = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except (KeyError, ValueError):
            raise FormatError(path, f"line {n}", "expected numeric x, y, z columns") from None
        if not np.all(np.isfinite(p)):
            raise FormatError(path, f"line {n}", f"x, y, z contain NaN or infinity: {p.tolist()}")
        if system == "RAS":
            p = p * np.array([-1.0, -1.0, 1.0])
        out.append(Markup(row.get("label", f"F-{len(out) + 1}"), p / 1000.0, row.get("desc", "")))
        where.append(f"line {n} label")
    if not out:
        raise FormatError(path, None, "no control points")
    _unique_names(out, where, path)
    return out
