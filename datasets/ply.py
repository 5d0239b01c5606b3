"""A strict PLY reader for the surfaces the arm is checked against: vertices (with normals when
present) and polygon faces, ASCII or binary, any other properties and elements read past.

Strict because a scene decides clearances: Open3D's reader fills a file cut short with zeros (or
stale bytes), reads garbage face lists as faces, and crashes on a header whose counts undercount
its body. Here the body must hold exactly what the header declares, counts and indices must be
whole numbers in range, faces must be where readers look for them, and every error names the
file and the element.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import FormatError

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
FACE_LISTS = ("vertex_indices", "vertex_index")
MAX_HEADER_BYTES = 1 << 20


@dataclass
class PlyProperty:
    name: str
    type: str                 # numpy type of the value (of each item, for a list)
    count_type: str | None    # numpy type of a list's count; None for a scalar


@dataclass
class PlyElement:
    name: str
    count: int
    props: list[PlyProperty]


@dataclass
class PlySurface:
    vertices: np.ndarray                 # (N,3)
    normals: np.ndarray | None           # (N,3) when the file has nx, ny, nz
    triangles: np.ndarray | None         # (F,3) vertex indices (polygons as fans), None for a cloud


def read_ply(path: Path | str) -> PlySurface:
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, start = _header(path, data)
    try:
        if fmt == "ascii":
            columns = _ascii_body(path, data[start:], elements)
        else:
            columns = _binary_body(path, data[start:], elements, "<" if fmt == "binary_little_endian" else ">")
    except FormatError:
        raise
    except (ValueError, OverflowError) as e:     # what the checks did not foresee: still the file's fault
        raise FormatError(path, None, f"unreadable PLY body ({e})") from None
    vertex = columns.get("vertex")
    if not vertex or len(vertex["x"]) == 0:
        raise FormatError(path, "element vertex", "expected vertices; found none")
    V = np.column_stack([vertex[n] for n in "xyz"]).astype(float)
    N = None
    if all(n in vertex for n in ("nx", "ny", "nz")):
        N = np.column_stack([vertex[n] for n in ("nx", "ny", "nz")]).astype(float)
    face = columns.get("face")
    F = _triangles(path, next(face[n] for n in FACE_LISTS if n in face), len(V)) if face else None
    return PlySurface(V, N, F)


def _header(path: Path, data: bytes) -> tuple[str, list[PlyElement], int]:
    lines, pos = [], 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0 or nl > MAX_HEADER_BYTES:
            raise FormatError(path, None, "expected a PLY header ending in an 'end_header' line "
                                          f"within {MAX_HEADER_BYTES >> 20} MiB")
        line = data[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if line == "end_header":
            break
        lines.append(line)
    if not lines or lines[0] != "ply":
        raise FormatError(path, None, "expected a PLY file (its first line 'ply')")
    fmt, elements = None, []
    for line in lines[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) == 3:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            if not w[2].isdigit():
                raise FormatError(path, f"element {w[1]}", f"expected a count >= 0, got {w[2]!r}")
            if any(e.name == w[1] for e in elements):
                raise FormatError(path, f"element {w[1]}", "declared twice")
            elements.append(PlyElement(w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _TYPES:
            elements[-1].props.append(PlyProperty(w[2], _TYPES[w[1]], None))
        elif w[0] == "property" and elements and len(w) == 5 and w[1] == "list" and {w[2], w[3]} <= set(_TYPES):
            if _TYPES[w[2]][0] == "f":
                raise FormatError(path, f"element {elements[-1].name}", f"list {w[4]}: a count of type {w[2]}")
            elements[-1].props.append(PlyProperty(w[4], _TYPES[w[3]], _TYPES[w[2]]))
        else:
            raise FormatError(path, None, f"unreadable PLY header line {line!r}")
        if w[0] == "property" and [p.name for p in elements[-1].props].count(elements[-1].props[-1].name) > 1:
            raise FormatError(path, f"element {elements[-1].name}", f"property {elements[-1].props[-1].name} declared twice")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(path, "format", f"expected ascii or binary_little/big_endian, got {fmt!r}")
    for e in elements:
        lists = {p.name: p for p in e.props if p.count_type is not None and p.name in FACE_LISTS}
        if e.name == "face" and e.count and len(lists) != 1:
            raise FormatError(path, "element face", "expected one list of vertex indices (vertex_indices)")
        if e.name != "face" and lists:
            raise FormatError(path, f"element {e.name}", "faces of vertex indices: expected them in element face")
        if lists and next(iter(lists.values())).type[0] == "f":
            raise FormatError(path, "element face", "vertex indices of a floating-point type")
        if e.name == "vertex" and not {"x", "y", "z"} <= {p.name for p in e.props if p.count_type is None}:
            raise FormatError(path, "element vertex", f"expected properties x, y, z; got {[p.name for p in e.props]}")
    return fmt, elements, pos


def _fixed_dtype(e: PlyElement, order: str, lengths: list[int]) -> np.dtype:
    """One row of `e` as a structured type, each list holding the given number of items."""
    fields, k = [], 0
    for p in e.props:
        if p.count_type is None:
            fields.append((p.name, order + p.type))
        else:
            fields.append((p.name + "#n", order + p.count_type))
            fields.append((p.name, order + p.type, (lengths[k],)))
            k += 1
    return np.dtype(fields)


def _binary_body(path: Path, body: bytes, elements: list[PlyElement], order: str) -> dict:
    out, at = {}, 0
    for e in elements:
        if e.count == 0:
            out[e.name] = {}
            continue
        lengths = _binary_first_lengths(path, body, at, e, order)
        dt = _fixed_dtype(e, order, lengths)
        end = at + e.count * dt.itemsize
        rows = np.frombuffer(body, dt, e.count, at) if end <= len(body) else None
        lists = [p for p in e.props if p.count_type is not None]
        if rows is not None and all(np.all(rows[p.name + "#n"] == n) for p, n in zip(lists, lengths)):
            out[e.name] = {p.name: rows[p.name] for p in e.props}      # every row alike: one read
        else:
            out[e.name], end = _binary_rows(path, body, at, e, order)
        at = end
    if at != len(body):
        raise FormatError(path, None, f"{len(body) - at} bytes follow the elements the header declares: "
                                      "are its counts wrong?")
    return out


def _binary_first_lengths(path: Path, body: bytes, at: int, e: PlyElement, order: str) -> list[int]:
    lengths = []
    for p in e.props:
        size = np.dtype(p.count_type or p.type).itemsize
        if at + size > len(body):
            raise FormatError(path, f"element {e.name}", f"the header declares {e.count}, the file ends before "
                                                         "them: is it cut short?")
        if p.count_type is None:
            at += size
            continue
        n = int(np.frombuffer(body, order + p.count_type, 1, at)[0])
        if n < 0:
            raise FormatError(path, f"element {e.name}", f"list {p.name} of {n} items")
        lengths.append(n)
        at += size + n * np.dtype(p.type).itemsize
    return lengths


def _binary_rows(path: Path, body: bytes, at: int, e: PlyElement, order: str) -> tuple[dict, int]:
    """Rows whose lists differ in length (mixed polygons), one at a time."""
    cols: dict[str, list] = {p.name: [] for p in e.props}
    for k in range(e.count):
        for p in e.props:
            ct = np.dtype(order + (p.count_type or p.type))
            if at + ct.itemsize > len(body):
                raise FormatError(path, f"element {e.name}", f"the header declares {e.count}, the file ends at "
                                                             f"{e.name} {k}: is it cut short?")
            v = np.frombuffer(body, ct, 1, at)[0]
            at += ct.itemsize
            if p.count_type is None:
                cols[p.name].append(v)
                continue
            n, it = int(v), np.dtype(order + p.type)
            if n < 0 or at + n * it.itemsize > len(body):
                raise FormatError(path, f"element {e.name}", f"{e.name} {k}: list {p.name} of {n} items "
                                                             "past the file's end: is it cut short, or its counts wrong?")
            cols[p.name].append(np.frombuffer(body, it, n, at))
            at += n * it.itemsize
    return {p.name: (cols[p.name] if p.count_type else np.array(cols[p.name])) for p in e.props}, at


def _ascii_body(path: Path, body: bytes, elements: list[PlyElement]) -> dict:
    rows = [r.split() for r in body.decode("ascii", "replace").splitlines()]
    rows = [r for r in rows if r]
    need = sum(e.count for e in elements)
    if len(rows) != need:
        raise FormatError(path, None, f"the header declares {need} element lines, the file holds {len(rows)}: "
                                      f"{'is it cut short?' if len(rows) < need else 'are its counts wrong?'}")
    out, at = {}, 0
    for e in elements:
        out[e.name] = _ascii_element(path, e, rows[at:at + e.count]) if e.count else {}
        at += e.count
    return out


def _ascii_element(path: Path, e: PlyElement, rows: list[list[str]]) -> dict:
    where = f"element {e.name}"
    widths = {len(r) for r in rows}
    if len(widths) == 1 and rows:           # every row alike: one table, its list counts checked
        table = np.array(rows, dtype=float)
        cols, c = {}, 0
        for p in e.props:
            if p.count_type is None:
                cols[p.name], c = table[:, c], c + 1
                continue
            n = table[0, c]
            if not np.all(table[:, c] == n) or n < 0 or n != int(n):
                break                         # lists differ in length (or are wrong): row by row
            cols[p.name], c = _whole(path, where, p, table[:, c + 1:c + 1 + int(n)]), c + 1 + int(n)
        else:
            if c == table.shape[1]:
                return cols
    cols = {p.name: [] for p in e.props}
    for k, r in enumerate(rows):
        c = 0
        for p in e.props:
            if c >= len(r):
                raise FormatError(path, where, f"{e.name} {k}: expected more numbers on its line")
            if p.count_type is None:
                cols[p.name].append(float(r[c]))
                c += 1
                continue
            n = float(r[c])
            if n < 0 or n != int(n) or c + 1 + int(n) > len(r):
                raise FormatError(path, where, f"{e.name} {k}: its line does not hold the {r[c]} items it counts")
            cols[p.name].append(_whole(path, where, p, np.array(r[c + 1:c + 1 + int(n)], dtype=float)))
            c += 1 + int(n)
        if c != len(r):
            raise FormatError(path, where, f"{e.name} {k}: expected {c} numbers on its line, got {len(r)}")
    return {p.name: (cols[p.name] if p.count_type else np.array(cols[p.name])) for p in e.props}


def _whole(path: Path, where: str, p: PlyProperty, values: np.ndarray) -> np.ndarray:
    """A list of an integer type read from text: whole numbers, or the file is wrong."""
    if p.type[0] in "iu":
        if not np.all(np.isfinite(values)) or np.any(values != np.round(values)):
            raise FormatError(path, where, f"list {p.name}: expected whole numbers")
        return values.astype(np.int64)
    return values


def _triangles(path: Path, polys, n_vertices: int) -> np.ndarray:
    """Faces as triangles (a polygon as a fan about its first vertex), indices checked."""
    if isinstance(polys, np.ndarray):
        groups = [polys.reshape(len(polys), -1)]
    else:
        sizes = np.array([len(p) for p in polys])
        groups = [np.array([polys[i] for i in np.flatnonzero(sizes == s)]).reshape(-1, s) for s in np.unique(sizes)]
    tris = []
    for G in groups:
        if len(G) and G.shape[1] < 3:
            raise FormatError(path, "element face", f"a face of {G.shape[1]} vertices (at least 3)")
        for j in range(1, G.shape[1] - 1):
            tris.append(np.column_stack([G[:, 0], G[:, j], G[:, j + 1]]))
    F = np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
    if len(F) and (F.min() < 0 or F.max() >= n_vertices):
        raise FormatError(path, "element face", f"expected vertex indices 0-{n_vertices - 1}, got {F.min()}-{F.max()}")
    return F
