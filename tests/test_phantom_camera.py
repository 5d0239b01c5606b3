"""The phantom camera against independent computations: plane depth, the noise model, distortion."""

import cv2
import numpy as np
import pytest

from ugrt.datasets.phantom_body import box_mesh
from ugrt.datasets.phantom_camera import (DepthNoise, Scene, Surface, depth_sigma_m, measure_depth, pixel_rays)
from ugrt.datasets.session import StreamIntrinsics
from ugrt.robot.transforms import look_at, make_T, rot_x, rot_y

INTR = StreamIntrinsics(848, 480, 612.0, 611.0, 425.5, 238.0, "brown_conrady", np.array([0.04, -0.06, 4e-4, -3e-4, 0.0]))


@pytest.fixture(scope="module")
def rays():
    return pixel_rays(INTR)


def _wall(T_base_plane: np.ndarray) -> Scene:
    """A 4 m x 4 m slab whose front face is the plane z = 0 of `T_base_plane` (facing -z)."""
    V, F = box_mesh([-2, -2, 0.0], [2, 2, 0.05])
    return Scene([Surface("wall", V @ T_base_plane[:3, :3].T + T_base_plane[:3, 3], F, (0.5, 0.5, 0.5))])


def test_pixel_rays_reproject_through_opencv(rays):
    """Our undistorted rays, projected by OpenCV's own distortion model, land on their pixel centres."""
    sub = rays.rays[::37, ::41].reshape(-1, 3)
    uv, _ = cv2.projectPoints(sub, np.zeros(3), np.zeros(3), INTR.K, INTR.coeffs)
    v, u = np.meshgrid(np.arange(0, 480, 37), np.arange(0, 848, 41), indexing="ij")
    assert np.abs(uv.reshape(-1, 2) - np.stack([u.ravel(), v.ravel()], -1)).max() < 1e-3


@pytest.mark.parametrize("tilt_deg", [0.0, 35.0])
def test_plane_depth_at_known_distance(rays, tilt_deg):
    """Ray-cast depth of a (tilted) plane equals the analytic ray-plane intersection; noisy depth is unbiased."""
    d0 = 0.40
    T_base_plane = make_T(rot_y(np.radians(tilt_deg)) @ rot_x(np.radians(tilt_deg / 2)), [0, 0, d0])
    scene = _wall(T_base_plane)
    T_base_cam = np.eye(4)
    hit = scene.cast(T_base_cam, rays)
    n, p0 = T_base_plane[:3, 2], T_base_plane[:3, 3]
    z_true = (n @ p0) / (rays.rays @ n)  # ray (x, y, 1) * z meets the plane n.(p - p0) = 0
    ideal = measure_depth(hit, DepthNoise(subpixel=0.0, dropouts=False), np.random.default_rng(0))
    sigma = depth_sigma_m(z_true)
    assert np.all(ideal > 0)
    assert np.abs(ideal - z_true).max() < 0.01 * sigma.min()
    noisy = np.stack([measure_depth(hit, DepthNoise(), np.random.default_rng(k)) for k in range(3)])
    ok = noisy > 0
    bias = np.mean((noisy - z_true)[ok])
    assert abs(bias) < 0.02 * sigma.mean()  # the mean over ~1e6 pixels: well under sigma


@pytest.mark.parametrize("z", [0.30, 0.50, 0.80])
def test_depth_noise_matches_model(rays, z):
    """Empirical std over a burst of 10 frames of a fronto-parallel plane is within 10 % of the model."""
    scene = _wall(make_T(np.eye(3), [0, 0, z]))
    small = rays.rays[140:340, 300:548]  # the central region: incidence well below the dropout angles
    hit = scene.cast(np.eye(4), small)
    rng = np.random.default_rng(int(z * 100))
    frames = np.stack([measure_depth(hit, DepthNoise(), rng) for _ in range(10)])
    assert (frames > 0).mean() > 0.99
    err = (frames - hit.z_m)[frames > 0]
    model = depth_sigma_m(z)
    assert abs(err.std() / model - 1.0) < 0.10
    # and quantised to the 0.1 mm depth units the session stores: still within 10 %
    q = np.round(frames / 1e-4) * 1e-4
    assert abs((q - hit.z_m)[frames > 0].std() / model - 1.0) < 0.10


def test_grazing_angles_drop_out(rays):
    """A plane seen at 80 deg loses most pixels, one seen head-on keeps (nearly) all."""
    rng = np.random.default_rng(1)
    head_on = measure_depth(_wall(make_T(np.eye(3), [0, 0, 0.4])).cast(np.eye(4), rays), DepthNoise(), rng)
    T_g = look_at([0, 0, 0], [0, 0, 1])  # camera at origin looking +z
    grazing_plane = make_T(rot_y(np.radians(80.0)), [0, 0, 0.6])
    hit = _wall(grazing_plane).cast(T_g, rays)
    central = np.isfinite(hit.z_m) & (hit.z_m < 2.5)
    grazing = measure_depth(hit, DepthNoise(), rng)
    assert (head_on > 0).mean() > 0.99
    assert (grazing[central] > 0).mean() < 0.6
