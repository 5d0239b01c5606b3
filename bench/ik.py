"""Benchmark: collision-aware perpendicular probe IK (ugrt) vs the vendor SDK's IK vs ikpy.

    .venv/bin/python bench/ik.py            # full: 125 targets in each of the phantom's 4 regions
    .venv/bin/python bench/ik.py --quick    # 15 per region (or UGRT_BENCH_QUICK=1)
    .venv/bin/python bench/ik.py --phantom DIR   # reuse a `make_phantom` output (else one is made)

Scene: the phantom world's skin + couch mesh (truth/body_base.ply). Targets: skin points (mesh
vertices, area-weighted normals) within 25 mm of each region's markers, at the phantom's own
placement (datasets/phantom.py BODY_CENTRE_BASE and the regions of phantom_body.py were chosen so
the RM65-6F with the 160 mm probe reaches every region perpendicularly from one base placement;
the closed-form reach is printed below). Only targets with at least one collision-free
perpendicular configuration (exhaustive check: 72 spins x 8 closed-form branches, exact
clearance) enter the comparison, so a failure is a solver failure, not an impossible target.

Solvers, all from the same start (the home configuration) on the same targets:
  ugrt    casadi + Ipopt, probe axis within 0.5 deg, free spin, 20 mm clearance, joint margins
  vendor  Robotic_Arm Algo.rm_algo_inverse_kinematics: full 6-D pose (spin: home's, projected),
          no collision model
  ikpy    position + probe axis (orientation_mode "Z", free spin), no collision model
Every answer is judged by the same independent check: numpy FK, exact mesh distances.
Timing is wall-clock on a shared 2-core machine: noisy; compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent

from ugrt.datasets.io import atomic_write_json  # noqa: E402
from ugrt.robot.analytic_ik import ik_all  # noqa: E402
from ugrt.robot.collision import capsule_segments, load_collision_model  # noqa: E402
from ugrt.robot.ik import IKConfig, ProbeIK, probe_frame  # noqa: E402
from ugrt.robot.kinematics import RM65_6F, default_probe_tool, fk  # noqa: E402
from ugrt.robot.scene import load_scene, vertex_normals  # noqa: E402
from ugrt.robot.simulator import DEFAULT_HOME_RAD  # noqa: E402
from ugrt.robot.transforms import T_to_pose6, rot_x, rot_z  # noqa: E402

MODEL = RM65_6F
TOOL = default_probe_tool().T_flange_tool
POS_TOL_M = 0.1e-3
AXIS_TOL_DEG = 0.5


# ---- the world --------------------------------------------------------------------------

def phantom_dir(arg: str | None, seed: int) -> Path:
    if arg:
        return Path(arg)
    from ugrt.datasets.phantom import PhantomConfig, make_phantom
    out = Path(tempfile.mkdtemp(prefix="ugrt-bench-ik-"))
    print(f"making a phantom (seed {seed}) in {out} ...", flush=True)
    make_phantom(out, PhantomConfig.small(seed=seed))
    return out


def region_targets(ply: Path, truth_dir: Path, n_per_region: int, rng: np.random.Generator):
    import open3d as o3d
    from ugrt.datasets.truth import read_truth
    mesh = o3d.io.read_triangle_mesh(str(ply))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    N = vertex_normals(V, F)
    markers = read_truth(truth_dir).targets
    out = {}
    for r in sorted({m.region for m in markers}):
        M = np.array([m.base_m for m in markers if m.region == r])
        d = np.min(np.linalg.norm(V[:, None, :] - M[None], axis=-1), axis=1)
        idx = np.nonzero(d < 0.025)[0]
        # The mesh normals must agree with the markers' (outward, skin side).
        mk = np.array([m.normal_base for m in markers if m.region == r])
        ok = np.max(N[idx] @ mk.T, axis=1) > 0.5
        idx = rng.permutation(idx[ok])[: 40 * n_per_region]
        out[r] = (V[idx], N[idx])
    return out


def reach_count(P: np.ndarray, Nn: np.ndarray, margin_rad: float = np.radians(3.0)) -> int:
    lo, hi = MODEL.lower_rad + margin_rad, MODEL.upper_rad - margin_rad
    spins = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    T_pf = np.linalg.inv(TOOL)
    cnt = 0
    for p, n in zip(P, Nn):
        T = np.zeros((len(spins), 4, 4))
        T[:, :3, :3] = probe_frame(-n, spins)
        T[:, :3, 3] = p
        T[:, 3, 3] = 1.0
        Q, valid = ik_all(MODEL, T @ T_pf)
        cnt += int(np.any(valid & np.all((Q >= lo) & (Q <= hi), axis=-1)))
    return cnt


def feasible(ik: ProbeIK, p: np.ndarray, n: np.ndarray, n_spins: int = 72) -> bool:
    """Exhaustive oracle: some perpendicular closed-form configuration passes the exact check."""
    spins = np.linspace(0, 2 * np.pi, n_spins, endpoint=False)
    T = np.zeros((n_spins, 4, 4))
    T[:, :3, :3] = probe_frame(-n, spins)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    Q, valid = ik_all(MODEL, T @ ik.T_probe_flange)
    Q = Q.reshape(-1, 6)[valid.reshape(-1)]
    Q = Q[np.all((Q >= ik.lbx) & (Q <= ik.ubx), axis=1)]
    if len(Q) == 0:
        return False
    Q = Q[ik.scene.quick_clearance(ik.segments_batch(Q), ik.radii + ik.margin_m)]
    return any(ik.check(q, p, -n).ok for q in Q[:8])


# ---- the baselines ----------------------------------------------------------------------

def vendor_solver():
    try:
        from Robotic_Arm import rm_robot_interface as rm
    except ImportError:
        return None
    algo = rm.Algo(rm.rm_robot_arm_model_e.RM_MODEL_RM_65_E, rm.rm_force_type_e.RM_MODEL_RM_SF_E)
    T_home = fk(MODEL, DEFAULT_HOME_RAD, TOOL)
    T_pf = np.linalg.inv(TOOL)

    def solve(p, n):
        z = -n / np.linalg.norm(n)
        x = T_home[:3, 0] - (T_home[:3, 0] @ z) * z
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else probe_frame(z, np.zeros(1))[0][:, 0]
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = p
        params = rm.rm_inverse_kinematics_params_t(list(np.degrees(DEFAULT_HOME_RAD)),
                                                   list(T_to_pose6(T @ T_pf)), 1)
        ret, q = algo.rm_algo_inverse_kinematics(params)
        return (np.radians(np.asarray(q, dtype=float)) if ret == 0 else None)
    return solve


def ikpy_solver():
    try:
        from ikpy.chain import Chain
        from ikpy.link import OriginLink, URDFLink
    except ImportError:
        return None
    import warnings
    from scipy.spatial.transform import Rotation
    links = [OriginLink()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i, r in enumerate(MODEL.dh):
            # Rx(alpha) Tx(a) Rz(theta + offset) Tz(d) = [Tx(a) Rx(alpha) Rz(offset) Tz(d)] Rz(theta)
            R = rot_x(r.alpha_prev_rad) @ rot_z(r.offset_rad)
            links.append(URDFLink(f"j{i + 1}", origin_translation=np.array([r.a_prev_m, 0, 0]) + R @ [0, 0, r.d_m],
                                  origin_orientation=Rotation.from_matrix(R).as_euler("xyz"), rotation=[0, 0, 1],
                                  bounds=(MODEL.lower_rad[i], MODEL.upper_rad[i])))
    links.append(URDFLink("probe", origin_translation=TOOL[:3, 3], origin_orientation=[0, 0, 0], joint_type="fixed"))
    chain = Chain(links, active_links_mask=[False] + [True] * 6 + [False])
    q_chk = MODEL.random_configurations(3, np.random.default_rng(0))
    for q in q_chk:   # the chain is our DH table, exactly
        assert np.abs(chain.forward_kinematics([0, *q, 0]) - fk(MODEL, q, TOOL)).max() < 1e-9
    init = [0.0, *DEFAULT_HOME_RAD, 0.0]

    def solve(p, n):
        sol = chain.inverse_kinematics(p, -n, orientation_mode="Z", initial_position=init)
        return np.asarray(sol[1:7], dtype=float)
    return solve


# ---- judging ----------------------------------------------------------------------------

def judge(ik: ProbeIK, q, p, n) -> dict:
    if q is None or not np.all(np.isfinite(q)):
        return {"returned": False}
    T = fk(MODEL, q, TOOL)
    pe = float(np.linalg.norm(T[:3, 3] - p))
    ae = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ -n, -1, 1))))
    clr = float(ik.scene.capsule_clearances(capsule_segments(MODEL, ik.collision, q, TOOL), ik.radii).min())
    limits = bool(MODEL.within_limits(q))
    pose_ok = pe <= POS_TOL_M and ae <= AXIS_TOL_DEG and limits
    return {"returned": True, "pos_m": pe, "axis_deg": ae, "clearance_m": clr, "limits": limits,
            "pose_ok": pose_ok, "ok": pose_ok and clr >= ik.margin_m - 1e-9}


def summarize(rows: list[dict], times: list[float]) -> dict:
    n = len(rows)
    ret = [r for r in rows if r["returned"]]
    ok = [r for r in rows if r.get("ok")]
    pose = [r for r in rows if r.get("pose_ok")]

    def stat(key, f, rs):
        v = [r[key] for r in rs]
        return float(f(v)) if v else float("nan")
    t = np.asarray(times)
    return {"n": n, "success": len(ok) / n, "pose_ok": len(pose) / n, "returned": len(ret) / n,
            "pos_err_max_mm": stat("pos_m", np.max, pose) * 1e3, "pos_err_median_mm": stat("pos_m", np.median, pose) * 1e3,
            "axis_err_max_deg": stat("axis_deg", np.max, pose), "axis_err_median_deg": stat("axis_deg", np.median, pose),
            "clearance_min_mm": stat("clearance_m", np.min, pose) * 1e3,
            "collisions": sum(1 for r in pose if r["clearance_m"] < 0.02),
            "time_median_ms": float(np.median(t) * 1e3), "time_p95_ms": float(np.percentile(t, 95) * 1e3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("UGRT_BENCH_QUICK")))
    ap.add_argument("--phantom", help="an existing make_phantom output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-region", type=int, default=None)
    args = ap.parse_args()
    per_region = args.per_region or (15 if args.quick else 125)
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()
    pdir = phantom_dir(args.phantom, args.seed)
    tdir = pdir / "truth"
    print("loading the scene ...", flush=True)
    scene = load_scene(tdir / "body_base.ply")
    cm = load_collision_model()
    cands = region_targets(tdir / "body_base.ply", tdir, per_region, rng)
    vendor, ikpy = vendor_solver(), ikpy_solver()
    solvers = {"ugrt": None, "vendor": vendor, "ikpy": ikpy}
    rows = {k: [] for k in solvers}
    times = {k: [] for k in solvers}
    cpu = {k: [] for k in solvers}
    regions = {}
    ik = ProbeIK(MODEL, TOOL, cm, scene, IKConfig())
    for r, (P, Nn) in cands.items():
        chosen, infeasible = [], 0
        for p, n in zip(P, Nn):
            if len(chosen) == per_region or infeasible >= 4 * per_region:
                break
            if feasible(ik, p, n):
                chosen.append((p, n))
            else:
                infeasible += 1
        regions[r] = {"targets": len(chosen), "infeasible_skipped": infeasible,
                      "reach_at_phantom_placement": reach_count(P[:24], Nn[:24]) / min(24, len(P))}
        print(f"region {r}: {len(chosen)} feasible targets ({infeasible} infeasible skipped)", flush=True)
        if not chosen:
            continue
        ik.solve(*chosen[0], DEFAULT_HOME_RAD)      # warm the caches (BVH, casadi) before timing
        for p, n in chosen:
            c0 = time.process_time()
            res = ik.solve(p, n, DEFAULT_HOME_RAD)
            cpu["ugrt"].append(time.process_time() - c0)
            times["ugrt"].append(res.time_s)
            jr = judge(ik, res.q if res.success else None, p, n)
            jr["region"] = r
            jr["claimed"] = res.success
            rows["ugrt"].append(jr)
            for name in ("vendor", "ikpy"):
                f = solvers[name]
                if f is None:
                    continue
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    q = f(p, n)
                except Exception:
                    q = None
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
                jr = judge(ik, q, p, n)
                jr["region"] = r
                rows[name].append(jr)
    summary = {k: summarize(rows[k], times[k]) for k in solvers if rows[k]}
    for k in summary:
        summary[k]["cpu_median_ms"] = float(np.median(cpu[k]) * 1e3)
        summary[k]["cpu_p95_ms"] = float(np.percentile(cpu[k], 95) * 1e3)
    per_region = {k: {r: summarize([x for x in rows[k] if x["region"] == r],
                                   [t for x, t in zip(rows[k], times[k]) if x["region"] == r])["success"]
                      for r in regions} for k in summary}
    false_claims = sum(1 for x in rows["ugrt"] if x["claimed"] and not x.get("ok"))
    result = {"bench": "ik", "quick": args.quick, "phantom": str(pdir), "seed": args.seed,
              "targets": {"pos_tol_mm": POS_TOL_M * 1e3, "axis_tol_deg": AXIS_TOL_DEG, "clearance_mm": 20.0},
              "regions": regions, "summary": summary, "success_by_region": per_region,
              "ugrt_false_claims": false_claims, "wall_s": time.perf_counter() - t_start,
              "load_average": list(os.getloadavg()),
              "note": "timing on a shared 2-core machine: noisy; success judged by one independent check"}
    out = atomic_write_json(ROOT / "results" / "ik.json", result)
    print()
    print(f"{'solver':8s} {'n':>4s} {'success':>8s} {'pose ok':>8s} {'pos max mm':>10s} {'axis max':>9s} "
          f"{'clr min mm':>10s} {'collide':>7s} {'t med ms':>8s} {'t p95 ms':>8s} {'cpu med':>7s} {'cpu p95':>7s}")
    for k, s in summary.items():
        print(f"{k:8s} {s['n']:4d} {s['success'] * 100:7.1f}% {s['pose_ok'] * 100:7.1f}% {s['pos_err_max_mm']:10.4f} "
              f"{s['axis_err_max_deg']:9.3f} {s['clearance_min_mm']:10.1f} {s['collisions']:7d} "
              f"{s['time_median_ms']:8.1f} {s['time_p95_ms']:8.1f} {s['cpu_median_ms']:7.1f} {s['cpu_p95_ms']:7.1f}")
    print("success by region:", {k: {r: f"{v * 100:.1f}%" for r, v in d.items()} for k, d in per_region.items()})
    print(f"ugrt answers claimed ok but failing the independent check: {false_claims}")
    print("reach at the phantom's own placement (closed form, no collisions):",
          {r: f"{v['reach_at_phantom_placement'] * 100:.0f}%" for r, v in regions.items()})
    print(f"wrote {out} ({result['wall_s']:.0f} s; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores: wall-clock times are inflated, CPU times less so)")


if __name__ == "__main__":
    main()
