"""3D Slicer's own MRML core (slicer-core), headless, for the tests: files loaded by the storage
node that Slicer's Add Data uses for them, into a scene whose coordinates are RAS millimetres."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class SlicerScene:
    def __init__(self):
        import slicer_core as sc

        self.sc, self.scene = sc, sc.vtkMRMLScene()

    def load(self, node, storage, path: Path):
        return store(self.scene, node, storage, path)

    def model_points_ras(self, path: Path) -> np.ndarray:
        node = self.load(self.sc.vtkMRMLModelNode(), self.sc.vtkMRMLModelStorageNode(), path)
        return vtk_points(node.GetPolyData())

    def markups(self, path: Path) -> list[tuple[str, np.ndarray, str]]:
        """(label, RAS position in mm, description) of each control point."""
        node = self.load(self.sc.vtkMRMLMarkupsFiducialNode(), self.sc.vtkMRMLMarkupsJsonStorageNode(), path)
        out = []
        for i in range(node.GetNumberOfControlPoints()):
            p = [0.0, 0.0, 0.0]
            node.GetNthControlPointPosition(i, p)
            out.append((node.GetNthControlPointLabel(i), np.array(p), node.GetNthControlPointDescription(i)))
        return out

    def volume(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        """The voxels [k, j, i] and Slicer's RAS -> IJK matrix."""
        import vtk
        from vtkmodules.util.numpy_support import vtk_to_numpy

        node = self.load(self.sc.vtkMRMLScalarVolumeNode(), self.sc.vtkMRMLVolumeArchetypeStorageNode(), path)
        img = node.GetImageData()
        nx, ny, nz = img.GetDimensions()
        m = vtk.vtkMatrix4x4()
        node.GetRASToIJKMatrix(m)
        return vtk_to_numpy(img.GetPointData().GetScalars()).reshape(nz, ny, nx), matrix(m)


def store(scene, node, storage, path: Path, write: bool = False):
    """Slicer's own read (or write) of `node` through `storage`; fails the test when Slicer does."""
    if node.GetScene() is None:
        scene.AddNode(node)
    scene.AddNode(storage)
    node.SetAndObserveStorageNodeID(storage.GetID())
    storage.SetFileName(str(path))
    ok = storage.WriteData(node) if write else storage.ReadData(node)
    assert ok == 1, f"Slicer could not {'write' if write else 'read'} {path}"
    return node


def matrix(m) -> np.ndarray:
    """A vtkMatrix4x4 as an array."""
    return np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])


def vtk_points(polydata) -> np.ndarray:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    return vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)


def on_skin(hu: np.ndarray, ras_to_ijk: np.ndarray, p_ras: np.ndarray, every: int = 1) -> tuple[int, float]:
    """How many points fall inside the CT, and the share of those (every `every`-th, for speed)
    with air (< -500 HU) and tissue (> -200 HU) within a voxel or two: points on the skin."""
    ijk = np.rint((ras_to_ijk @ np.c_[p_ras, np.ones(len(p_ras))].T).T[:, :3]).astype(int)
    inside = ijk[np.all((ijk >= 2) & (ijk < np.array(hu.shape[::-1]) - 2), axis=1)]
    near = [hu[k - 1:k + 2, j - 2:j + 3, i - 2:i + 3] for i, j, k in inside[::every]]
    return len(inside), float(np.mean([b.min() < -500 and b.max() > -200 for b in near])) if near else 0.0
