"""The analytic pelvis of the phantom world: skin surface, four regions, organs, bone, tumour, markers.

A CIRS 404A-like female pelvis section (~0.32 m wide, 0.22 m deep, 0.30 m long). Coordinates
are the *body frame*: the CT's LPS axes (x to the patient's left, y posterior, z superior), in
metres, with the origin on the body axis at mid-length; `BodyModel.c_ct` is that origin in CT
coordinates (`p_ct = p_body + c_ct`).

The skin is a radial function r(phi, z) around the body axis, phi = atan2(x, -y) (0 = anterior,
+90 deg = patient left): a super-ellipse whose half-width grows towards the hips, flattened
posteriorly where the phantom rests on the couch, with the paper's four regions shaped on it:

  1 flat      a planar patch on the upper anterior surface
  2 concave   an inguinal-like depression, anterior left
  3 convex    a bulge low on the anterior right
  4 strongly curved  a tight ridge antero-laterally on the left

Regions 2 and 3 differ in sign, the taper differs superiorly and inferiorly, so neither the
left-right nor the head-feet flip is a near-symmetry of the surface (a real pelvis breaks them
no more strongly). Everything below is vectorised numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth minimum (log-sum-exp, width k): rounds the corners where two surfaces meet."""
    m = np.minimum(a, b)
    return m - k * np.log(np.exp(-(a - m) / k) + np.exp(-(b - m) / k))


def smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Bump:
    """A Gaussian radial offset centred at (phi0, z0): amplitude (m, + outwards), widths along arc and z."""

    phi0_rad: float
    z0_m: float
    amplitude_m: float
    sigma_arc_m: float
    sigma_z_m: float

    def __call__(self, phi: np.ndarray, z: np.ndarray, arc_radius_m: float) -> np.ndarray:
        dphi = np.angle(np.exp(1j * (phi - self.phi0_rad)))  # wrapped to (-pi, pi]
        s = arc_radius_m * dphi
        return self.amplitude_m * np.exp(-0.5 * ((s / self.sigma_arc_m) ** 2 + ((z - self.z0_m) / self.sigma_z_m) ** 2))


@dataclass(frozen=True)
class Ellipsoid:
    name: str
    label: int
    centre_m: tuple[float, float, float]
    radii_m: tuple[float, float, float]
    hu: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Approximate signed distance (m), exact on the surface and good near it; p (...,3) body frame."""
        r = np.asarray(self.radii_m)
        q = (p - np.asarray(self.centre_m)) / r
        k0 = np.linalg.norm(q, axis=-1)
        k1 = np.linalg.norm(q / r, axis=-1)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


@dataclass(frozen=True)
class Region:
    id: int
    kind: str
    phi_rad: float
    z_m: float


@dataclass(frozen=True)
class Marker:
    """A white skin marker (a localisation target): name like 'R1-1', its region, point and outward normal."""

    name: str
    region: int
    p_body: np.ndarray
    n_body: np.ndarray


@dataclass
class BodyModel:
    half_width_m: float = 0.160       # x half-axis at mid-length
    half_depth_m: float = 0.120       # y half-axis (anterior); the back is flat at back_y_m
    back_y_m: float = 0.100           # posterior flat (rests on the couch): total depth 0.22 m
    exponent: float = 2.4             # super-ellipse exponent (> 2: boxier than an ellipse)
    half_length_m: float = 0.150      # |z| <= half_length: flat end faces like the phantom's slab
    taper: float = 0.07               # half-width grows by this fraction from superior to inferior end
    flat_y_m: float = 0.108           # region 1: anterior plane at y = -flat_y_m
    flat_z_m: tuple[float, float] = (0.015, 0.135)
    bumps: tuple[Bump, ...] = ()
    regions: tuple[Region, ...] = ()
    organs: tuple[Ellipsoid, ...] = ()
    bones: tuple[Ellipsoid, ...] = ()
    tumour: Ellipsoid = Ellipsoid("tumour", 6, (0.012, 0.005, -0.03), (0.012, 0.010, 0.014), 75.0)
    c_ct: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.02, 0.10]))
    markers: list[Marker] = field(default_factory=list)
    couch_top_thickness_m: float = 0.05
    couch_half_width_m: float = 0.26
    couch_half_length_m: float = 0.60
    smooth_m: float = 0.006
    arc_radius_m: float = 0.14        # radius used to turn angle offsets into arc length for the bumps

    # ---- the skin as r(phi, z) ------------------------------------------------------------

    def radius(self, phi: np.ndarray, z: np.ndarray) -> np.ndarray:
        phi = np.asarray(phi, dtype=float)
        z = np.asarray(z, dtype=float)
        s, c = np.sin(phi), np.cos(phi)
        a = self.half_width_m * (1.0 - self.taper * (z / self.half_length_m) * 0.5)
        b = self.half_depth_m
        n = self.exponent
        r = ((np.abs(s) / a) ** n + (np.abs(c) / b) ** n) ** (-1.0 / n)
        big = 10.0
        with np.errstate(divide="ignore"):
            r_back = np.where(c < -1e-6, self.back_y_m / np.maximum(-c, 1e-6), big)
            r_front = np.where(c > 1e-6, self.flat_y_m / np.maximum(c, 1e-6), big)
        r = smin(r, np.minimum(r_back, big), self.smooth_m)
        w_flat = smoothstep(z, self.flat_z_m[0], self.flat_z_m[0] + 0.02) * (
            1.0 - smoothstep(z, self.flat_z_m[1] - 0.02, self.flat_z_m[1]))
        r = r + w_flat * (smin(r, np.minimum(r_front, big), self.smooth_m) - r)
        for bump in self.bumps:
            r = r + bump(phi, z, self.arc_radius_m)
        return r

    def surface_point(self, phi: np.ndarray, z: np.ndarray) -> np.ndarray:
        r = self.radius(phi, z)
        return np.stack([r * np.sin(phi), -r * np.cos(phi), np.broadcast_to(z, r.shape)], axis=-1)

    def side_gradient(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, r: np.ndarray,
                      r_phi: np.ndarray, r_z: np.ndarray) -> np.ndarray:
        """Gradient of F = rho - r(phi, z) in body coordinates (unnormalised outward normal)."""
        rho = np.maximum(np.hypot(x, y), 1e-9)
        phi = np.arctan2(x, -y)
        u = np.stack([np.sin(phi), -np.cos(phi), np.zeros_like(phi)], -1)
        du = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
        ez = np.zeros_like(u)
        ez[..., 2] = 1.0
        return u - (r_phi / rho)[..., None] * du - np.asarray(r_z)[..., None] * ez

    def normal(self, phi: np.ndarray, z: np.ndarray, h: float = 1e-5) -> np.ndarray:
        """Outward unit normal of the side surface at (phi, z)."""
        p = self.surface_point(phi, z)
        r = self.radius(phi, z)
        r_phi = (self.radius(phi + h, z) - self.radius(phi - h, z)) / (2 * h)
        r_z = (self.radius(phi, z + h) - self.radius(phi, z - h)) / (2 * h)
        g = self.side_gradient(p[..., 0], p[..., 1], p[..., 2], r, r_phi, r_z)
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    # ---- meshes ---------------------------------------------------------------------------

    def skin_mesh(self, n_phi: int = 1024, dz_m: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
        """Closed triangle mesh of the skin (sides + flat end faces), body frame: (V (N,3), F (M,3))."""
        nz = int(round(2 * self.half_length_m / dz_m)) + 1
        phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
        z = np.linspace(-self.half_length_m, self.half_length_m, nz)
        P, Z = np.meshgrid(phi, z, indexing="ij")  # (n_phi, nz)
        V = self.surface_point(P, Z).reshape(-1, 3)
        idx = np.arange(n_phi * nz).reshape(n_phi, nz)
        i0, i1 = idx, np.roll(idx, -1, axis=0)
        a, b, c, d = i0[:, :-1], i1[:, :-1], i1[:, 1:], i0[:, 1:]
        # outward orientation: phi increases towards +x from anterior, z up -> (a, b, c) is counter-clockwise
        # seen from outside when phi rotates anterior -> left; flip if the test in `_orient` says so
        F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        caps_V, caps_F = [], []
        base = V.shape[0]
        for end, sign in ((0, -1.0), (nz - 1, 1.0)):
            centre = np.array([0.0, 0.0, z[end]])
            ring = idx[:, end]
            ci = base + len(caps_V)
            caps_V.append(centre)
            ring_next = np.roll(ring, -1)
            tri = np.stack([np.full(n_phi, ci), ring, ring_next], -1) if sign > 0 else \
                np.stack([np.full(n_phi, ci), ring_next, ring], -1)
            caps_F.append(tri)
        V = np.concatenate([V, np.array(caps_V)])
        F = np.concatenate([F] + caps_F)
        return V, _orient_outward(V, F)

    def couch_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The couch top as a box in the body frame: under the flat back, along z."""
        y0, y1 = self.back_y_m, self.back_y_m + self.couch_top_thickness_m
        return box_mesh([-self.couch_half_width_m, y0, -self.couch_half_length_m],
                        [self.couch_half_width_m, y1, self.couch_half_length_m])

    def region_point(self, region: Region) -> tuple[np.ndarray, np.ndarray]:
        """Centre of a region on the skin and its outward normal (body frame)."""
        return self.surface_point(region.phi_rad, region.z_m), self.normal(region.phi_rad, region.z_m)

    def inside(self, p: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Points (N,3, body frame) within `margin_m` of the body or the couch top (for arm clearance)."""
        phi = np.arctan2(p[:, 0], -p[:, 1])
        r = self.radius(phi, np.clip(p[:, 2], -self.half_length_m, self.half_length_m))
        in_body = (np.hypot(p[:, 0], p[:, 1]) < r + margin_m) & (np.abs(p[:, 2]) < self.half_length_m + margin_m)
        return in_body | self.on_couch(p, margin_m)

    def on_couch(self, p: np.ndarray, margin_m: float) -> np.ndarray:
        return (p[:, 1] > self.back_y_m - margin_m) & (np.abs(p[:, 0]) < self.couch_half_width_m + margin_m) & \
            (np.abs(p[:, 2]) < self.couch_half_length_m + margin_m)

    # ---- volumes --------------------------------------------------------------------------

    def all_ellipsoids(self) -> list[Ellipsoid]:
        return list(self.bones) + list(self.organs) + [self.tumour]


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return V, _orient_outward(V, F)


def _orient_outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Flip faces whose normal points towards the centroid (all our solids are star-shaped about it)."""
    centre = V.mean(axis=0)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.einsum("ij,ij->i", n, tri.mean(axis=1) - centre) >= 0
    F = F.copy()
    F[~out] = F[~out][:, [0, 2, 1]]
    return F


REGION_KINDS = {1: "flat", 2: "concave", 3: "convex", 4: "strongly curved"}
# (phi deg, z m) of each region's centre. Chosen with the arm's closed-form IK and the exact
# collision check (see phantom.py "Placement"): from BODY_CENTRE_BASE every skin point within 25 mm
# of a region's markers should take the 160 mm probe perpendicular, with its 30 mm approach and
# straight descent, inside the 3 deg joint margins. The RM65's wrist centre sits 0.33 m out along
# the normal, so normals spanning more than ~90 deg cannot all be reached: the regions lie over the
# anterior / antero-lateral pelvis (as in the paper's Figure 10), the convex one low on the right,
# the strongly curved ridge antero-laterally on the left, clear of the skin above the tumour.
REGION_PLACEMENT = {1: (0.0, 0.060), 2: (35.0, 0.030), 3: (-4.0, -0.100), 4: (70.0, -0.020)}


def make_body(rng: np.random.Generator, markers_per_region: int = 3) -> BodyModel:
    """A pelvis with per-seed variation of a few per cent in shape and a few mm in the inner anatomy."""
    j = lambda scale: 1.0 + scale * rng.uniform(-1.0, 1.0)  # noqa: E731
    deg = np.pi / 180.0
    regions = tuple(Region(i, REGION_KINDS[i], phi_deg * deg, z_m) for i, (phi_deg, z_m) in REGION_PLACEMENT.items())
    bumps = (
        Bump(regions[1].phi_rad, regions[1].z_m, -0.014 * j(0.1), 0.035, 0.030),
        Bump(regions[2].phi_rad, regions[2].z_m, 0.016 * j(0.1), 0.040, 0.035),
        Bump(regions[3].phi_rad, regions[3].z_m, 0.013 * j(0.1), 0.018, 0.025),
    )
    organs = (
        Ellipsoid("bladder", 2, (0.0, -0.045, -0.06), (0.040, 0.030, 0.035), 8.0),
        Ellipsoid("uterus", 3, (0.004, -0.002, -0.015), (0.032, 0.026, 0.042), 45.0),
        Ellipsoid("rectum", 4, (0.0, 0.055, -0.01), (0.017, 0.017, 0.065), 25.0),
    )
    bones = (
        Ellipsoid("sacrum", 5, (0.0, 0.078, 0.05), (0.048, 0.016, 0.065), 500.0),
        Ellipsoid("ilium_left", 5, (0.105, 0.045, 0.06), (0.030, 0.045, 0.060), 450.0),
        Ellipsoid("ilium_right", 5, (-0.105, 0.045, 0.06), (0.030, 0.045, 0.060), 450.0),
        Ellipsoid("femoral_head_left", 5, (0.088, 0.005, -0.095), (0.023, 0.023, 0.023), 600.0),
        Ellipsoid("femoral_head_right", 5, (-0.088, 0.005, -0.095), (0.023, 0.023, 0.023), 600.0),
        Ellipsoid("pubis", 5, (0.0, -0.07, -0.105), (0.045, 0.012, 0.018), 550.0),
    )
    t_c = np.array([0.012, 0.004, -0.028]) + rng.uniform(-0.006, 0.006, 3)
    tumour = Ellipsoid("tumour", 6, tuple(t_c), (0.012 * j(0.15), 0.010 * j(0.15), 0.014 * j(0.15)), 75.0)
    body = BodyModel(half_width_m=0.160 * j(0.03), half_depth_m=0.120 * j(0.03), taper=0.07 * j(0.2),
                     bumps=bumps, regions=regions, organs=organs, bones=bones, tumour=tumour,
                     c_ct=np.array([0.0, 0.02, 0.10]) + rng.uniform(-0.01, 0.01, 3))
    body.markers = _place_markers(body, markers_per_region)
    return body


def _place_markers(body: BodyModel, per_region: int) -> list[Marker]:
    """Markers around each region's centre: the centre first, then a ring 18 mm away (arc / z)."""
    out = []
    for reg in body.regions:
        for k in range(per_region):
            if k == 0:
                ds, dz = 0.0, 0.0
            else:
                ang = 2 * np.pi * (k - 1) / max(per_region, 3) + 0.4
                ds, dz = 0.018 * np.cos(ang), 0.018 * np.sin(ang)
            phi = reg.phi_rad + ds / body.arc_radius_m
            z = reg.z_m + dz
            out.append(Marker(f"R{reg.id}-{k + 1}", reg.id, body.surface_point(phi, z), body.normal(phi, z)))
    return out
