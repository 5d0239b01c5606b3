"""A CT written as a DICOM series, one file per slice (SimpleITK's DICOM series example), for the
tests that read DICOM: each slice its own position, orientation and UIDs."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import SimpleITK as sitk
from pydicom.uid import generate_uid

CT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.2"


def write_ct_series(folder: Path, img: sitk.Image, study_uid: str, series_uid: str, frame_uid: str | None = None,
                    name: Callable[[int], str] = lambda k: f"CT.{k + 1:03d}.dcm") -> None:
    """An int16 HU image as a DICOM CT series; `name(k)` is slice k's file name."""
    folder.mkdir(parents=True, exist_ok=True)
    direction = np.array(img.GetDirection()).reshape(3, 3)
    w = sitk.ImageFileWriter()
    w.KeepOriginalImageUIDOn()      # the UIDs set here, not new ones per file
    orientation = "\\".join(f"{x:.8f}" for x in (*direction[:, 0], *direction[:, 1]))
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        tags = [("0008|0016", CT_SOP_CLASS), ("0008|0018", generate_uid()), ("0008|0060", "CT"),
                ("0020|000d", study_uid), ("0020|000e", series_uid), ("0020|0037", orientation),
                ("0020|0032", "\\".join(f"{x:.6f}" for x in img.TransformIndexToPhysicalPoint((0, 0, k)))),
                ("0020|0013", str(k + 1)), ("0018|0050", f"{img.GetSpacing()[2]:.6f}"),
                ("0028|1052", "0"), ("0028|1053", "1")]
        if frame_uid is not None:
            tags.append(("0020|0052", frame_uid))
        for tag, val in tags:
            sl.SetMetaData(tag, val)
        w.SetFileName(str(folder / name(k)))
        w.Execute(sl)


def image_of(hu_kji: np.ndarray, spacing_m, origin_m, direction) -> sitk.Image:
    """A SimpleITK int16 image of HU on a grid given in metres (DICOM's millimetres inside)."""
    img = sitk.GetImageFromArray(np.rint(hu_kji).astype(np.int16))
    img.SetSpacing((np.asarray(spacing_m, float) * 1000).tolist())
    img.SetOrigin((np.asarray(origin_m, float) * 1000).tolist())
    img.SetDirection(np.asarray(direction, float).ravel().tolist())
    return img
