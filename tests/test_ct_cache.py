"""Per-CT cache of the extracted CTModel: hits equal fresh extractions, changes miss, damage is rebuilt."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_registration_world import make_ct

from ugrt.datasets.markups import Markup, write_mrk_json
from ugrt.registration.ct_cache import ENV_DIR, CTCacheWarning, cached_ct_model, ct_cache_key
from ugrt.registration.ct_io import Volume, write_volume
from ugrt.registration.ct_surface import CTSurfaceConfig


@pytest.fixture()
def ct_dir(tmp_path):
    d = tmp_path / "ct"
    d.mkdir()
    hu, lab = make_ct(spacing=(0.005, 0.005, 0.008))   # coarse: the cache, not the surface, is under test
    write_volume(d / "ct.nrrd", hu)
    write_volume(d / "labels.nii.gz", Volume(lab.array, lab.spacing_m, lab.origin_m, lab.direction))
    write_mrk_json(d / "t.mrk.json", [Markup("T1", np.array([0.0, -0.09, 0.0]))])
    return d


def _args(d):
    return (d / "ct.nrrd", d / "labels.nii.gz", {1: "body", 2: "tumor"}, d / "t.mrk.json")


def _assert_same(a, b):
    for n in ("points_ct", "normals_ct", "vertices_ct", "triangles", "tumour_centroid_ct", "tumour_extent_m",
              "tumour_axes_ct", "tumour_std_m"):
        np.testing.assert_array_equal(getattr(a, n), getattr(b, n), err_msg=n)
    assert a.body_volume_m3 == b.body_volume_m3
    assert [(t.name, t.source) for t in a.targets] == [(t.name, t.source) for t in b.targets]
    for ta, tb in zip(a.targets, b.targets):
        np.testing.assert_array_equal(ta.ct_m, tb.ct_m)
        np.testing.assert_array_equal(ta.normal_ct, tb.normal_ct)


def test_second_extraction_is_served_from_cache_and_equal(ct_dir, tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_DIR, str(tmp_path / "cache"))
    first = cached_ct_model(*_args(ct_dir))
    assert not first.hit and first.path.is_file() and first.path.parent == tmp_path / "cache"
    assert first.model.tumour_centroid_ct is not None and len(first.model.targets) == 1
    second = cached_ct_model(*_args(ct_dir))
    assert second.hit and second.key == first.key and second.warning == ""
    _assert_same(first.model, second.model)
    # no stray temp files beside the entry
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [first.path.name]


def test_changed_ct_byte_labels_or_config_miss(ct_dir, tmp_path):
    cache = tmp_path / "cache"
    base = cached_ct_model(*_args(ct_dir), cache_dir=cache)
    other = cached_ct_model(*_args(ct_dir), config=CTSurfaceConfig(sample_m=0.003), cache_dir=cache)
    assert not other.hit and other.key != base.key
    assert len(other.model.points_ct) < len(base.model.points_ct)
    names = ct_cache_key(ct_dir / "ct.nrrd", ct_dir / "labels.nii.gz", {1: "body", 2: "gtv"}, ct_dir / "t.mrk.json")
    assert names != base.key
    raw = bytearray((ct_dir / "ct.nrrd").read_bytes())
    raw[-1] ^= 0x01                                   # one byte of the compressed voxel data
    (ct_dir / "ct.nrrd").write_bytes(bytes(raw))
    assert ct_cache_key(*_args(ct_dir)) != base.key
    assert cached_ct_model(*_args(ct_dir), cache_dir=cache, use_cache=False).path is None


def test_dicom_folder_hashes_every_file(tmp_path):
    d = tmp_path / "dicom"
    d.mkdir()
    for i in range(3):
        (d / f"IM{i}.dcm").write_bytes(bytes([i]) * 10)
    k0 = ct_cache_key(d)
    assert ct_cache_key(d) == k0
    (d / "IM1.dcm").write_bytes(bytes([9]) * 10)
    k1 = ct_cache_key(d)
    assert k1 != k0
    (d / "IM3.dcm").write_bytes(b"x")
    assert ct_cache_key(d) not in (k0, k1)



@pytest.mark.parametrize("header", ["ct.nhdr", "ct.mhd"])
def test_detached_header_hashes_its_data_file(tmp_path, header):
    # the header stays byte-identical when only the voxels change: the data file must be in the key
    import SimpleITK as sitk

    arr = np.zeros((3, 4, 5), np.int16)
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / header))
    data = [f for f in tmp_path.iterdir() if f.name != header]
    assert len(data) == 1                              # SimpleITK wrote the header and one data file
    hdr = (tmp_path / header).read_bytes()
    k0 = ct_cache_key(tmp_path / header)
    arr[1, 2, 3] = 7
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / header))
    assert (tmp_path / header).read_bytes() == hdr
    assert ct_cache_key(tmp_path / header) != k0


def test_nrrd_list_data_files_hash_the_folder(tmp_path):
    (tmp_path / "ct.nhdr").write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n"
                                      "data file: LIST 2\ns0.raw\ns1.raw\n")
    for n in ("s0.raw", "s1.raw"):
        (tmp_path / n).write_bytes(b"\0" * 8)
    k0 = ct_cache_key(tmp_path / "ct.nhdr")
    (tmp_path / "s1.raw").write_bytes(b"\1" * 8)
    assert ct_cache_key(tmp_path / "ct.nhdr") != k0


def test_code_digest_covers_the_markups_and_rt_structure_set_readers(monkeypatch):
    from pathlib import Path

    import ugrt.datasets.markups as markups
    import ugrt.datasets.rtstruct as rtstruct
    from ugrt.registration import ct_cache

    read = []
    real = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: read.append(self.resolve()) or real(self))
    ct_cache._code_digest()
    assert Path(markups.__file__).resolve() in read and Path(rtstruct.__file__).resolve() in read

@pytest.mark.parametrize("damage", ["truncate", "foreign"])
def test_damaged_entry_is_rebuilt_with_a_warning(ct_dir, tmp_path, damage):
    cache = tmp_path / "cache"
    first = cached_ct_model(*_args(ct_dir), cache_dir=cache)
    if damage == "truncate":
        raw = first.path.read_bytes()
        first.path.write_bytes(raw[: len(raw) // 2])
    else:  # a valid entry of another CT under this name: its embedded key does not match
        other = cached_ct_model(*_args(ct_dir), config=CTSurfaceConfig(sample_m=0.004), cache_dir=cache)
        other.path.replace(first.path)
    with pytest.warns(CTCacheWarning, match="ignored and rebuilt"):
        again = cached_ct_model(*_args(ct_dir), cache_dir=cache)
    assert not again.hit and "rebuilt" in again.warning
    _assert_same(first.model, again.model)
    third = cached_ct_model(*_args(ct_dir), cache_dir=cache)   # the rebuilt entry is good again
    assert third.hit
    _assert_same(first.model, third.model)


def test_cli_ct_extract_fills_the_cache(ct_dir, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from ugrt.localize.cli import app

    monkeypatch.setenv(ENV_DIR, str(tmp_path / "cache"))
    (ct_dir / "labels.json").write_text(json.dumps({"1": "body", "2": "tumor"}))
    r = CliRunner().invoke(app, ["ct", "extract", str(ct_dir / "ct.nrrd"), "-l", str(ct_dir / "labels.nii.gz"),
                                 "--targets", str(ct_dir / "t.mrk.json"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert cached_ct_model(*_args(ct_dir)).hit


def test_prune_keeps_the_most_recently_used(tmp_path):
    import os

    from ugrt.registration.ct_cache import prune

    for n in range(5):
        f = tmp_path / f"{n}.npz"
        f.write_bytes(b"x")
        os.utime(f, (1000 + n, 1000 + n))
    os.utime(tmp_path / "0.npz", (5000, 5000))       # used last
    prune(tmp_path, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.npz", "4.npz"]
