"""Atomic file writes and validated JSON reads shared by every reader and writer.

A write goes to a temporary file in the same folder and is renamed into place, so an
interrupted run never leaves a partial result behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..robot.errors import UgrtError


class FormatError(UgrtError, ValueError):
    """Bad input: names the file, the field and what was expected."""

    def __init__(self, path: Path | str, field: str | None, message: str):
        self.path = Path(path)
        self.field = field
        self.message = message
        where = f"{self.path}" + (f": field '{field}'" if field else "")
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # raised in a worker process, it crosses back pickled
        return type(self), (self.path, self.field, self.message)


def atomic_write_with(path: Path | str, writer: Callable[[Path], Any]) -> Path:
    """Let `writer` fill a temporary file (keeping the suffix, for libraries that sniff it), then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(path.suffixes) or ".tmp"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name.split('.')[0]}.tmp.", suffix=suffix)
    os.close(fd)
    try:
        writer(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    return atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(obj: Any, indent: int | None = 2) -> str:
    return json.dumps(obj, indent=indent, default=_to_jsonable)


def atomic_write_json(path: Path | str, obj: Any, indent: int | None = 2) -> Path:
    return atomic_write_bytes(path, (dumps(obj, indent) + "\n").encode())


def atomic_write_jsonl(path: Path | str, rows: list[Any]) -> Path:
    return atomic_write_bytes(path, "".join(dumps(r, None) + "\n" for r in rows).encode())


def read_json(path: Path | str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(path, None, f"not valid JSON ({e})") from None


def read_jsonl(path: Path | str) -> list[Any]:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise FormatError(path, f"line {i}", f"not valid JSON ({e})") from None
    return rows


# ---- field validators: each names the file and field on failure -------------------------

def get(obj: dict, key: str, path: Path, prefix: str = "") -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise FormatError(path, prefix + key, "missing")
    return obj[key]


def as_float(value: Any, path: Path, field: str, *, positive: bool = False,
             lo: float | None = None, hi: float | None = None, hint: str = "") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise FormatError(path, field, f"expected a finite number, got {value!r}")
    v = float(value)
    if positive and v <= 0:
        raise FormatError(path, field, f"expected a positive number, got {v}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise FormatError(path, field, f"expected a value in [{lo}, {hi}], got {v}{hint}")
    return v


def as_vector(value: Any, path: Path, field: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FormatError(path, field, f"expected a list of numbers, got {value!r}") from None
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise FormatError(path, field, f"expected {n if n else 'a list of'} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FormatError(path, field, "contains NaN or infinity")
    return a


def as_pose(value: Any, path: Path, field: str, max_translation_m: float = 10.0) -> np.ndarray:
    """A 4x4 rigid transform in metres: orthonormal rotation, bottom row [0 0 0 1]."""
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FormatError(path, field, "expected a 4x4 nested list of numbers") from None
    if T.shape != (4, 4):
        raise FormatError(path, field, f"expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise FormatError(path, field, "contains NaN or infinity")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise FormatError(path, field, f"bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
    if err > 1e-5:
        raise FormatError(path, field, f"rotation is not orthonormal (deviation {err:.2e})")
    if np.linalg.norm(T[:3, 3]) > max_translation_m:
        raise FormatError(path, field, f"translation {np.linalg.norm(T[:3, 3]):.1f} exceeds "
                          f"{max_translation_m} m: it looks like millimetres where metres are due")
    return T
