"""Per-CT cache of the extracted CTModel: the planning CT is the same at every treatment fraction.

Key: SHA-256 over the bytes of the CT volume (every file of a DICOM folder, sorted; with a detached
.nhdr / .mhd header, the data files it names; both halves of a .hdr/.img pair), the label map, the
label names, the targets markups, the CTSurfaceConfig fields, the cache format version and the
source of the extraction code and of the markups reader (an edited extractor must not be answered
by an old surface).
An entry is one uncompressed .npz written atomically; its embedded metadata repeats the key, so a
truncated, foreign or stale file is never trusted: it is reported with a warning and rebuilt.
The folder keeps the MAX_ENTRIES most recently used entries.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .ct_surface import CTModel, CTSurfaceConfig, CTTarget, extract_ct_model

CACHE_FORMAT = 1
ENV_DIR = "UGRT_CACHE_DIR"
MAX_ENTRIES = 16
# modules whose source shapes an entry (the markups reader: targets are cached too; the label names;
# the RT structure set reader: its contours filled are the labels)
_CODE_MODULES = ("ugrt.registration.ct_surface", "ugrt.registration.ct_io", "ugrt.registration.ct_cache",
                 "ugrt.datasets.markups", "ugrt.datasets.labels", "ugrt.datasets.rtstruct")
_ARRAYS = ("points_ct", "normals_ct", "vertices_ct", "triangles")
_OPTIONAL = ("tumour_centroid_ct", "tumour_extent_m", "tumour_axes_ct", "tumour_std_m", "skin_above_tumour_ct",
             "tumour_centroid_cov_ct")


class CTCacheWarning(UserWarning):
    """A cache entry could not be used (corrupt, mismatching) or written; the CT was extracted afresh."""


@dataclass
class CTLookup:
    model: CTModel
    hit: bool            # served from the cache
    key: str
    path: Path | None    # the entry (None with the cache off)
    warning: str = ""    # why an existing entry was not used, or could not be stored


def cache_root(cache_dir: Path | str | None = None) -> Path:
    """`cache_dir`, else $UGRT_CACHE_DIR, else ~/.cache/ugrt/ct."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get(ENV_DIR)
    return Path(env) if env else Path.home() / ".cache" / "ugrt" / "ct"


def _hash_file(h, path: Path) -> None:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


# Formats SimpleITK reads from two files found by name, header + voxels (either may be the one
# given): Analyze / NIfTI pairs (ITK gzips either half), Stimulate. (Bruker 2dseq, MR only, reads
# parameter files from its folders and is not a CT format.)
_PAIRED = {".hdr": (".img", ".img.gz"), ".hdr.gz": (".img.gz", ".img"), ".img": (".hdr", ".hdr.gz"),
           ".img.gz": (".hdr.gz", ".hdr"), ".spr": (".sdt",), ".sdt": (".spr",)}


def _detached_data(p: Path) -> list[Path]:
    """The other files the voxels of `p` are read from (none when they are all in `p`).

    A detached NRRD says `data file:` (or `datafile:`), MetaImage `ElementDataFile =`; paths are
    relative to the header. The LIST and printf-pattern forms name many files: every file beside
    the header. A paired format's other half has the same stem (_PAIRED).
    """
    name = p.name.lower()
    for suffix in _PAIRED:
        if name.endswith(suffix):
            stem = name[: -len(suffix)]
            wanted = {stem + other for other in _PAIRED[suffix]}
            return sorted(f for f in p.parent.iterdir() if f.name.lower() in wanted and f.is_file())
    if name.endswith((".nhdr", ".nrrd")):
        sep, keys = ":", ("data file", "datafile")
    elif name.endswith((".mhd", ".mha")):
        sep, keys = "=", ("elementdatafile",)
    else:
        return []
    with open(p, "rb") as f:
        head = f.read(1 << 16).decode("latin-1")   # headers are text and short; voxels may follow
    value = None
    for line in head.splitlines():
        if not line.strip():
            break                                   # an NRRD header ends at its first blank line
        key, _, rest = line.partition(sep)
        if key.strip().lower() in keys:
            value = rest.strip()
            break                                   # MetaImage: the last field, voxels follow
    if not value or value.upper() == "LOCAL":
        return []
    tokens = value.split()
    if tokens[0].upper() == "LIST" or ("%" in tokens[0] and len(tokens) >= 4):
        return sorted(f for f in p.parent.iterdir() if f.is_file() and f != p)
    data = Path(value)
    return [data if data.is_absolute() else p.parent / data]


def _digest(path: Path | str | None) -> str:
    """SHA-256 of a file (with the data files its header names), or of every file under a folder
    (relative name + bytes, sorted); "-" for none."""
    if path is None:
        return "-"
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file())  # a series is read from one folder level
        for f in files:
            h.update(f.relative_to(p).as_posix().encode() + b"\0")
            _hash_file(h, f)
            h.update(b"\0")
    elif p.is_file():
        _hash_file(h, p)
        for f in _detached_data(p):
            h.update(b"\0" + f.name.encode() + b"\0")
            if f.is_file():   # a missing data file: extraction raises; the name keeps the key distinct
                _hash_file(h, f)
    else:
        # extraction will raise the proper FormatError; the key only needs to be distinct
        return "missing"
    return h.hexdigest()


def _code_digest() -> str:
    from importlib.util import find_spec

    h = hashlib.sha256()
    for mod in _CODE_MODULES:
        h.update(Path(find_spec(mod).origin).read_bytes())
    return h.hexdigest()


def ct_cache_key(volume: Path | str | None, labels: Path | str | None = None,
                 labels_names: dict[int, str] | None = None, targets: Path | str | None = None,
                 config: CTSurfaceConfig | None = None) -> str:
    doc = {"format": CACHE_FORMAT, "code": _code_digest(),
           "volume": _digest(volume), "labels": _digest(labels), "targets": _digest(targets),
           "labels_names": sorted((int(k), str(v)) for k, v in (labels_names or {}).items()),
           "config": asdict(config or CTSurfaceConfig())}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _pack(model: CTModel, key: str) -> dict[str, np.ndarray]:
    arrays = {n: np.asarray(getattr(model, n)) for n in _ARRAYS}
    if arrays["triangles"].size and arrays["triangles"].max() < 2 ** 31:
        arrays["triangles"] = arrays["triangles"].astype(np.int32)   # a third of the entry; int64 again on load
    for n in _OPTIONAL:
        v = getattr(model, n)
        if v is not None:
            arrays[n] = np.asarray(v, float)
    t = model.targets
    arrays["target_ct_m"] = np.array([x.ct_m for x in t], float).reshape(len(t), 3)
    arrays["target_normal_ct"] = np.array([x.normal_ct if x.normal_ct is not None else [np.nan] * 3 for x in t],
                                          float).reshape(len(t), 3)
    meta = {"format": CACHE_FORMAT, "key": key, "body_volume_m3": model.body_volume_m3,
            "source": model.source, "optional": [n for n in _OPTIONAL if n in arrays],
            "targets": [{"name": x.name, "source": x.source, "has_normal": x.normal_ct is not None} for x in t],
            "warnings": list(model.warnings)}   # what the extraction assumed: a hit must say it again
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return arrays


def _unpack(path: Path, key: str) -> CTModel:
    """The cached model, or ValueError saying why the entry cannot be trusted."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {n: z[n] for n in z.files}
        meta = json.loads(data["meta"].tobytes().decode())
    except Exception as e:  # a truncated zip fails in many ways (BadZipFile, EOFError, OSError, ...)
        raise ValueError(f"unreadable ({type(e).__name__}: {e})") from None
    if meta.get("format") != CACHE_FORMAT or meta.get("key") != key:
        raise ValueError(f"format {meta.get('format')} / key {str(meta.get('key'))[:12]} do not match this CT")
    missing = [n for n in (*_ARRAYS, *meta["optional"], "target_ct_m", "target_normal_ct") if n not in data]
    if missing:
        raise ValueError(f"missing arrays {missing}")
    P, N, V, F = (data[n] for n in _ARRAYS)
    T = data["target_ct_m"]
    ok = (P.ndim == 2 and P.shape[1] == 3 and N.shape == P.shape and V.ndim == 2 and V.shape[1] == 3
          and F.ndim == 2 and F.shape[1] == 3 and len(T) == len(meta["targets"]) == len(data["target_normal_ct"])
          and (F.size == 0 or (F.min() >= 0 and F.max() < len(V))) and np.isfinite(P).all() and np.isfinite(N).all())
    if not ok:
        raise ValueError("arrays have inconsistent shapes or values")
    opt = {n: data.get(n) for n in _OPTIONAL}
    targets = [CTTarget(m["name"], T[i].copy(), data["target_normal_ct"][i].copy() if m["has_normal"] else None,
                        m["source"]) for i, m in enumerate(meta["targets"])]
    return CTModel(P, N, V, F.astype(np.int64), opt["tumour_centroid_ct"], opt["tumour_extent_m"], opt["tumour_axes_ct"],
                   opt["tumour_std_m"], targets, float(meta["body_volume_m3"]), dict(meta["source"]),
                   skin_above_tumour_ct=opt["skin_above_tumour_ct"], tumour_centroid_cov_ct=opt["tumour_centroid_cov_ct"],
                   warnings=[str(w) for w in meta.get("warnings", [])])


def store(path: Path, model: CTModel, key: str) -> Path:
    """Write an entry atomically (temp file in the same folder + rename): readers see all or nothing."""
    from ..datasets.io import atomic_write_with

    arrays = _pack(model, key)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a temp name
            np.savez(f, **arrays)

    return atomic_write_with(path, write)


def prune(root: Path, keep: int = MAX_ENTRIES) -> None:
    """Keep the `keep` most recently used entries (each ~20 MB; every CT or extractor edit adds one)."""
    try:
        entries = sorted(root.glob("*.npz"), key=lambda f: f.stat().st_mtime, reverse=True)
        for f in entries[keep:]:
            f.unlink(missing_ok=True)
    except OSError:
        pass  # another process pruned the same file first; nothing is lost


def cached_ct_model(volume: Path | str | None, labels: Path | str | None = None,
                    labels_names: dict[int, str] | None = None, targets: Path | str | None = None,
                    config: CTSurfaceConfig | None = None, cache_dir: Path | str | None = None,
                    use_cache: bool = True) -> CTLookup:
    """extract_ct_model through the cache: a valid entry is loaded, anything else is rebuilt and stored."""
    cfg = config or CTSurfaceConfig()
    if not use_cache:
        return CTLookup(extract_ct_model(volume, labels, labels_names, targets, cfg), False, "", None)
    key = ct_cache_key(volume, labels, labels_names, targets, cfg)
    path = cache_root(cache_dir) / f"{key}.npz"
    note = ""
    if path.exists():
        try:
            model = _unpack(path, key)
            # the same bytes may sit at another path than when the entry was made
            model.source = {"volume": str(volume) if volume is not None else "",
                            "labels": str(labels) if labels is not None else ""}
            try:
                os.utime(path)   # recently used: pruned last
            except OSError:
                pass
            return CTLookup(model, True, key, path)
        except ValueError as e:
            note = f"CT cache entry {path} ignored and rebuilt: {e}"
            warnings.warn(note, CTCacheWarning, stacklevel=2)
    model = extract_ct_model(volume, labels, labels_names, targets, cfg)
    try:
        store(path, model, key)
        prune(path.parent)
    except OSError as e:  # a read-only home must not stop a localisation
        msg = f"CT cache entry {path} not written: {e}"
        warnings.warn(msg, CTCacheWarning, stacklevel=2)
        note = f"{note}; {msg}" if note else msg
    return CTLookup(model, False, key, path, note)
