"""3D Slicer point markups: `.mrk.json` (schema markups-schema-v1.0.3) and legacy `.fcsv`.

Slicer stores control points in millimetres; `coordinateSystem` is LPS (current Slicer) or RAS
(older files and .fcsv without a header saying otherwise). Points come back in metres, LPS.
Only point lists give targets; points whose positionStatus is not "defined" (skipped, preview,
undefined) are left out.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import _JSON_TYPES, FormatError, as_vector, atomic_write_json, get, read_json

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
           "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
                        "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
                        "measurements": [], "display": {"visibility": True, "opacity": 1.0}}],
           "name": list_name}
    atomic_write_json(path, doc)


def read_markups(path: Path | str) -> list[Markup]:
    path = Path(path)
    if path.suffix == ".fcsv":
        return _read_fcsv(path)
    doc = read_json(path)
    out: list[Markup] = []
    lists = get(doc, "markups", path)
    if not isinstance(lists, list):
        raise FormatError(path, "markups", f"expected a list of markups, got {_kind(lists)}")
    for m_i, m in enumerate(lists):
        if not isinstance(m, dict):
            raise FormatError(path, f"markups[{m_i}]", f"expected a JSON object (a markup), got {_kind(m)}")
        system = str(m.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise FormatError(path, f"markups[{m_i}].coordinateSystem", f"expected LPS or RAS, got {system!r}")
        units = str(m.get("coordinateUnits", "mm"))
        if units != "mm":
            raise FormatError(path, f"markups[{m_i}].coordinateUnits", f"expected 'mm', got {units!r}")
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
            pos = as_vector(get(cp, "position", path, f"markups[{m_i}].controlPoints[{c_i}]."), path, field, 3)
            label = cp.get("label")   # absent or null: Slicer's own default name
            out.append(Markup(str(label) if label not in (None, "") else f"P{c_i + 1}", pos * flip / 1000.0,
                              str(cp.get("description") or "")))
    if not out:
        raise FormatError(path, "markups", "no control points")
    return out


def _kind(value) -> str:
    """A JSON value's kind, for "expected ..., got a number" messages."""
    return "an object" if isinstance(value, dict) else _JSON_TYPES.get(type(value), type(value).__name__)


FCSV_SYSTEMS = {"0": "RAS", "1": "LPS", "RAS": "RAS", "LPS": "LPS"}   # Slicer's codes; 2 is IJK (voxel indices)


def _read_fcsv(path: Path) -> list[Markup]:
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    system, columns, out = "RAS", None, []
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
        cols = columns or ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID"]
        row = dict(zip(cols, cells))
        try:
            p = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except (KeyError, ValueError):
            raise FormatError(path, f"line {n}", "expected numeric x, y, z columns") from None
        if not np.all(np.isfinite(p)):
            raise FormatError(path, f"line {n}", f"x, y, z contain NaN or infinity: {p.tolist()}")
        if system == "RAS":
            p = p * np.array([-1.0, -1.0, 1.0])
        out.append(Markup(row.get("label", f"F-{len(out) + 1}"), p / 1000.0, row.get("desc", "")))
    if not out:
        raise FormatError(path, None, "no control points")
    return out
