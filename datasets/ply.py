"""A strict PLY reader for the surfaces the arm is checked against: vertices (with normals when
present) and polygon faces, ASCII or binary.

Strict because a scene decides clearances: Open3D's reader fills a file cut short with zeros (or
stale bytes), reads garbage face lists as faces, and crashes on a header whose counts undercount
its body. Here the body must hold exactly what the header declares, every face index must name a
vertex, and every error names the file and the element.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import FormatError

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
MAX_HEADER_BYTES = 1 << 20


@dataclass
class PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]        # (name, numpy type) of scalar properties
    lists: list[tuple[str, str, str]]   # (name, count type, item type) of list properties


@dataclass
class PlySurface:
    vertices: np.ndarray                 # (N,3)
    normals: np.ndarray | None           # (N,3) when the file has nx, ny, nz
    triangles: np.ndarray | None         # (F,3) vertex indices (polygons as fans), None for a cloud


def read_ply(path: Path | str) -> PlySurface:
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, start = _header(path, data)
    if fmt == "ascii":
        blocks = _ascii_body(path, data[start:], elements)
    else:
        blocks = _binary_body(path, data[start:], elements, "<" if fmt == "binary_little_endian" else ">")
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None or vertex.count == 0:
        raise FormatError(path, "element vertex", "expected vertices; found none")
    cols = blocks["vertex"][0]
    names = [p for p, _ in vertex.props]
    if not {"x", "y", "z"} <= set(names):
        raise FormatError(path, "element vertex", f"expected properties x, y, z; got {names}")
    V = np.column_stack([cols[n] for n in "xyz"]).astype(float)
    N = np.column_stack([cols[n] for n in ("nx", "ny", "nz")]).astype(float) if {"nx", "ny", "nz"} <= set(names) else None
    F = None
    if "face" in blocks and blocks["face"][1]:
        F = _triangles(path, blocks["face"][1][0], len(V))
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
            elements.append(PlyElement(w[1], int(w[2]), [], []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _TYPES:
            elements[-1].props.append((w[2], _TYPES[w[1]]))
        elif w[0] == "property" and elements and len(w) == 5 and w[1] == "list" and {w[2], w[3]} <= set(_TYPES):
            elements[-1].lists.append((w[4], _TYPES[w[2]], _TYPES[w[3]]))
        else:
            raise FormatError(path, None, f"unreadable PLY header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(path, "format", f"expected ascii or binary_little/big_endian, got {fmt!r}")
    for e in elements:
        if e.lists and (e.props or len(e.lists) > 1):
            raise FormatError(path, f"element {e.name}", "expected either scalar properties or one list")
    return fmt, elements, pos


def _ascii_body(path: Path, body: bytes, elements: list[PlyElement]) -> dict:
    if body.strip() and not body.rstrip(b" \t\r").endswith(b"\n"):
        raise FormatError(path, None, "its last line has no line end: is it cut short?")
    rows = [r for r in body.decode("ascii", "replace").splitlines() if r.strip()]
    need = sum(e.count for e in elements)
    if len(rows) != need:
        raise FormatError(path, None, f"the header declares {need} element lines, the file holds {len(rows)}: "
                                      f"{'is it cut short?' if len(rows) < need else 'are its counts wrong?'}")
    out, at = {}, 0
    for e in elements:
        part, at = rows[at:at + e.count], at + e.count
        try:
            if e.lists:
                vals = [np.array(r.split(), dtype=float) for r in part]
                bad = [k for k, v in enumerate(vals) if len(v) == 0 or len(v) != int(v[0]) + 1]
                if bad:
                    raise ValueError(f"{e.name} {bad[0]} does not hold the count of items it gives")
                out[e.name] = ({}, [[v[1:].astype(np.int64) for v in vals]])
            else:
                split = [r.split() for r in part]
                bad = next((k for k, r in enumerate(split) if len(r) != len(e.props)), None)
                if bad is not None:
                    raise ValueError(f"{e.name} {bad}: expected {len(e.props)} numbers per line, got {len(split[bad])}")
                table = np.array(split, dtype=float).reshape(e.count, len(e.props))
                out[e.name] = ({n: table[:, k] for k, (n, _) in enumerate(e.props)}, [])
        except ValueError as err:
            raise FormatError(path, f"element {e.name}", str(err)) from None
    return out


def _binary_body(path: Path, body: bytes, elements: list[PlyElement], order: str) -> dict:
    out, at = {}, 0
    for e in elements:
        if not e.lists:
            dt = np.dtype([(n, order + t) for n, t in e.props])
            end = at + e.count * dt.itemsize
            if end > len(body):
                raise FormatError(path, f"element {e.name}", f"the header declares {e.count}, the file ends "
                                                             "before them: is it cut short?")
            rec = np.frombuffer(body, dt, e.count, at)
            out[e.name], at = ({n: rec[n] for n, _ in e.props}, []), end
            continue
        _, ct, it = e.lists[0]
        polys, at = _binary_lists(path, body, at, e, np.dtype(order + ct), np.dtype(order + it))
        out[e.name] = ({}, [polys])
    if at != len(body):
        raise FormatError(path, None, f"{len(body) - at} bytes follow the elements the header declares: "
                                      "are its counts wrong?")
    return out


def _binary_lists(path: Path, body: bytes, at: int, e: PlyElement, ct: np.dtype, it: np.dtype):
    """A list element: all triangles in one read when the counts say so, else one by one."""
    tri = np.dtype([("n", ct), ("i", it, (3,))])
    end = at + e.count * tri.itemsize
    if end <= len(body) and e.count:
        rec = np.frombuffer(body, tri, e.count, at)
        if np.all(rec["n"] == 3):
            return [rec["i"].astype(np.int64)], end
    polys = []
    for k in range(e.count):
        if at + ct.itemsize > len(body):
            raise FormatError(path, f"element {e.name}", f"the header declares {e.count}, the file ends at "
                                                         f"{e.name} {k}: is it cut short?")
        n = int(np.frombuffer(body, ct, 1, at)[0])
        at += ct.itemsize
        if at + n * it.itemsize > len(body):
            raise FormatError(path, f"element {e.name}", f"{e.name} {k} lists {n} items past the file's end: "
                                                         "is it cut short, or its counts wrong?")
        polys.append(np.frombuffer(body, it, n, at).astype(np.int64))
        at += n * it.itemsize
    return polys, at


def _triangles(path: Path, polys: list, n_vertices: int) -> np.ndarray:
    if len(polys) == 1 and isinstance(polys[0], np.ndarray) and polys[0].ndim == 2:
        F = polys[0]
    else:
        if any(len(p) < 3 for p in polys):
            raise FormatError(path, "element face", "expected faces of at least 3 vertices")
        F = np.array([[p[0], p[k], p[k + 1]] for p in polys for k in range(1, len(p) - 1)], dtype=np.int64)
    F = F.reshape(-1, 3)
    if len(F) and (F.min() < 0 or F.max() >= n_vertices):
        raise FormatError(path, "element face", f"expected vertex indices 0-{n_vertices - 1}, got {F.min()}-{F.max()}")
    return F
