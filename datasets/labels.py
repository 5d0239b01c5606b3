"""Label-map names: which label is the body and which the tumour, and `labels.json` beside a label map.

One place for the names, so the CT extraction (registration), the session reader and the phantom
built from a given CT agree on what the tumour is.
"""

from __future__ import annotations

import json
from pathlib import Path

from .io import FormatError, read_json

BODY_NAMES = ("body", "skin", "external", "outer contour", "outline")
TUMOUR_NAMES = ("tumor", "tumour", "gtv", "ctv", "ptv", "lesion")


def find_label(names: dict[int, str], *candidates: str) -> int | None:
    """The label value whose name matches one of `candidates` (case-insensitive, prefix ok)."""
    low = {v: n.lower() for v, n in names.items()}
    for c in candidates:
        for v, n in low.items():
            if n == c:
                return v
    for c in candidates:
        for v, n in low.items():
            if n.startswith(c):
                return v
    return None


def read_label_names(path: Path) -> dict[int, str]:
    """`labels.json`: an object mapping label values (as strings) to names, e.g. {"1": "body"}."""
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise FormatError(path, None, f'expected an object mapping label values to names (e.g. {{"1": "body"}}), '
                                      f"got {'a list' if isinstance(raw, list) else type(raw).__name__}")
    out = {}
    for k, v in raw.items():
        try:
            value = int(k)
        except ValueError:
            raise FormatError(path, k, f'keys must be integer label values (e.g. {{"1": "body"}}), got {k!r}') from None
        if not isinstance(v, str):
            raise FormatError(path, k, f"expected the label's name (a string), got {json.dumps(v)}")
        out[value] = v
    return out


def slicer_segments(img) -> list[dict[str, str]]:
    """A 3D Slicer .seg.nrrd's segments from its `SegmentN_*` header keys (ID, Name, LabelValue,
    Layer when present); `img` is a SimpleITK Image or an ImageFileReader that read the header."""
    keys = set(img.GetMetaDataKeys())
    segs = []
    i = 0
    while f"Segment{i}_ID" in keys or f"Segment{i}_Name" in keys:
        segs.append({k: img.GetMetaData(f"Segment{i}_{k}") for k in ("ID", "Name", "LabelValue", "Layer")
                     if f"Segment{i}_{k}" in keys})
        i += 1
    return segs
