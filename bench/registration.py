"""Registration benchmark: ugrt vs the paper's pipeline on the same phantom sessions.

    .venv/bin/python bench/registration.py            # full: d435i + hard, 10 seeds, >= 200 random starts
    .venv/bin/python bench/registration.py --quick    # 2 seeds, d435i, 20 starts (or UGRT_BENCH_QUICK=1)

Per session (8 views x 10 frames, cached under /tmp/ugrt-bench-cache/registration/):
  - ugrt: weighted burst fusion, couch removal, kiss-icp stitching from FK, bounded FPFH/RANSAC +
    multistart, robust point-to-plane ICP, joint GTSAM graph with the hand-eye prior;
  - paper: best frame, Gaussian, DBSCAN per view, voxel, pairwise FPFH+RANSAC+ICP stitching,
    unbounded FPFH+RANSAC + point-to-point ICP.
Both start from the supine set-up (known head direction, a protocol fact) and share the CT model.
TRE at the tumour centroid and the skin targets (truth from the phantom, read here only).
Random starts: rotation about the couch normal (vertical) +-45 deg, about the other two axes
+-15 deg, translation +-100 mm, about the true pose; the surface registration (coarse + fine)
runs from each; success = TRE(tumour) < 2 mm; a "silent failure" is a wrong answer not flagged.
The calibration given to both is the phantom's hand-eye with a 0.05 deg / 0.3 mm covariance.
Timing on a shared 2-core machine is noisy: compare ratios, not absolute seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before Open3D loads: OpenMP spinning on a shared machine hurts

import numpy as np

from ugrt.calib.result import Calibration
from ugrt.datasets.io import atomic_write_json
from ugrt.datasets.session import read_session
from ugrt.datasets.truth import read_truth
from ugrt.registration.alignment import AlignConfig, align_ct_to_scan
from ugrt.registration.ct_surface import extract_ct_model
from ugrt.registration.pipeline import RegistrationConfig, register_session
from ugrt.robot.transforms import apply_T, make_T, rot_x, rot_y, rot_z

CACHE = Path(os.environ.get("UGRT_BENCH_CACHE", "/tmp/ugrt-bench-cache")) / "registration"
OUT = Path(__file__).resolve().parent / "results" / "registration.json"
PAPER_STARTS = 3


def session_dir(profile: str, seed: int) -> Path:
    from ugrt.datasets.phantom import PhantomConfig, make_phantom

    out = CACHE / f"{profile}-s{seed}"
    t0 = time.time()
    while out.exists() and not (out / "truth" / "truth.json").exists() and time.time() - t0 < 900:
        time.sleep(5)  # another process is writing this session
    if not (out / "truth" / "truth.json").exists():
        try:
            make_phantom(out, PhantomConfig(seed=seed, n_stations=0, n_views=8, frames_per_view=10, noise=profile))
        except Exception:
            make_phantom(out, PhantomConfig(seed=seed, n_stations=3, n_views=8, frames_per_view=10, noise=profile))
    return out


def tre_mm(T_est: np.ndarray, T_ref: np.ndarray, p_ct: np.ndarray) -> np.ndarray:
    p = np.atleast_2d(p_ct)
    return 1e3 * np.linalg.norm(apply_T(T_est, p) - apply_T(T_ref, p), axis=1)


def nominal_head(T_base_ct: np.ndarray) -> tuple[float, float, float]:
    """The protocol's head direction: the base axis nearest the CT's superior axis."""
    z = T_base_ct[:3, 2].copy()
    z[2] = 0.0
    k = int(np.argmax(np.abs(z)))
    h = np.zeros(3)
    h[k] = np.sign(z[k])
    return tuple(h)


def random_start(T_true: np.ndarray, centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    R = rot_z(np.radians(rng.uniform(-45, 45))) @ rot_x(np.radians(rng.uniform(-15, 15))) @ rot_y(np.radians(rng.uniform(-15, 15)))
    P = make_T(np.eye(3), centre) @ make_T(R, rng.uniform(-0.1, 0.1, 3)) @ make_T(np.eye(3), -centre)
    return P @ T_true


def view_errors_mm(T_base_cam: list[np.ndarray], T_true: list[np.ndarray], at_cam=np.array([0.0, 0.0, 0.45])) -> list[float]:
    return [float(1e3 * np.linalg.norm(apply_T(A, at_cam[None]) - apply_T(B, at_cam[None]))) for A, B in zip(T_base_cam, T_true)]


def run_session(profile: str, seed: int, n_starts: int, rng: np.random.Generator) -> dict:
    root = session_dir(profile, seed)
    s = read_session(root / "session")
    tr = read_truth(root / "truth")
    cov = np.diag([np.radians(0.05) ** 2] * 3 + [0.0003 ** 2] * 3)
    cal = Calibration("eye-in-hand", "graph", tr.T_flange_cam.copy(), cov, None, s.intrinsics)
    t0 = time.perf_counter()
    ct = extract_ct_model(s.ct.volume, s.ct.labels, s.ct.labels_names, s.ct.targets)
    t_ct = time.perf_counter() - t0
    head = nominal_head(tr.T_base_ct)
    targets_ct = np.array([t.ct_m for t in tr.targets]) if tr.targets else np.zeros((0, 3))
    T_true_cam = [T @ tr.T_flange_cam for T in tr.views_T_base_flange]
    row = {"profile": profile, "seed": seed, "ct_extract_s": t_ct, "n_ct_points": int(len(ct.points_ct))}
    for name, cfg in (("ugrt", RegistrationConfig(raise_on_failure=False, head_base=head)),
                      ("paper", dataclasses.replace(RegistrationConfig.paper(), raise_on_failure=False, head_base=head))):
        r = register_session(s, cal, cfg, ct_model=ct)
        T_cam_est = [v.T_base_flange @ (r.T_flange_cam if name == "ugrt" else tr.T_flange_cam) for v in s.views]
        stitched = [C @ T for C, T in zip(r.stitch_corrections, [v.T_base_flange @ cal.T_flange_cam for v in s.views])]
        row[name] = {"tre_tumour_mm": float(tre_mm(r.T_base_ct, tr.T_base_ct, tr.tumor_ct_m)[0]),
                     "tre_targets_mm": tre_mm(r.T_base_ct, tr.T_base_ct, targets_ct).tolist() if len(targets_ct) else [],
                     "converged": bool(r.converged), "failure": r.failure, "fitness": r.fitness, "rmse_mm": 1e3 * r.rmse_m,
                     "overlap": r.overlap, "timing_s": r.timing_s, "cpu_s": r.cpu_s,
                     "stitch_err_mm": float(np.median(view_errors_mm(stitched, T_true_cam))),
                     "fk_err_mm": float(np.median(view_errors_mm([v.T_base_flange @ cal.T_flange_cam for v in s.views], T_true_cam))),
                     "sd_tumour_mm": float(1e3 * np.sqrt(np.trace(_point_cov(r.cov_T_base_ct, r.T_base_ct, tr.tumor_ct_m))))
                     if np.all(np.isfinite(r.cov_T_base_ct)) else None}
        if name == "ugrt":
            body = r.body_cloud_base
            if r.ct_model.tumour_centroid_ct is not None:
                row["ct_tumour_err_mm"] = float(1e3 * np.linalg.norm(r.ct_model.tumour_centroid_ct - tr.tumor_ct_m))
    # random starts: surface registration (coarse + fine) from perturbed set-ups
    centre = tr.T_base_ct[:3, :3] @ tr.tumor_ct_m + tr.T_base_ct[:3, 3]
    starts = []
    for k in range(n_starts):
        S = random_start(tr.T_base_ct, centre, rng)
        c0 = time.process_time()
        a = align_ct_to_scan(body, ct, S, AlignConfig())
        ca = time.process_time() - c0
        row_s = {"ugrt_tre_mm": float(tre_mm(a.T_base_ct, tr.T_base_ct, tr.tumor_ct_m)[0]),
                 "ugrt_converged": bool(a.converged), "ugrt_cpu_s": ca}
        # The paper's unbounded FPFH + RANSAC ignores the start: a few runs (seeds) per session suffice.
        if k < PAPER_STARTS:
            c0 = time.process_time()
            b = align_ct_to_scan(body, ct, S, dataclasses.replace(AlignConfig.paper(), seed=k))
            row_s.update(paper_tre_mm=float(tre_mm(b.T_base_ct, tr.T_base_ct, tr.tumor_ct_m)[0]),
                         paper_cpu_s=time.process_time() - c0)
        starts.append(row_s)
    row["starts"] = starts
    return row


def _point_cov(cov6: np.ndarray, T_base_ct: np.ndarray, p_ct: np.ndarray) -> np.ndarray:
    """3x3 covariance in base of T_base_ct @ p for a right-perturbed pose: J = R [-[p]x, I]."""
    from ugrt.robot.transforms import skew

    J = T_base_ct[:3, :3] @ np.hstack([-skew(p_ct), np.eye(3)])
    return J @ cov6 @ J.T


def summarise(rows: list[dict]) -> dict:
    out = {}
    for prof in sorted({r["profile"] for r in rows}):
        rs = [r for r in rows if r["profile"] == prof]
        d = {"sessions": len(rs)}
        for name in ("ugrt", "paper"):
            tum = np.array([r[name]["tre_tumour_mm"] for r in rs])
            tgt = np.concatenate([r[name]["tre_targets_mm"] for r in rs]) if rs else np.zeros(0)
            stages, wall = {}, {}
            for r in rs:
                for k, v in r[name]["cpu_s"].items():
                    stages.setdefault(k, []).append(v)
                for k, v in r[name]["timing_s"].items():
                    wall.setdefault(k, []).append(v)
            d[name] = {"tre_tumour_median_mm": float(np.median(tum)), "tre_tumour_max_mm": float(np.max(tum)),
                       "tre_targets_median_mm": float(np.median(tgt)) if len(tgt) else None,
                       "tre_targets_p95_mm": float(np.percentile(tgt, 95)) if len(tgt) else None,
                       "converged": int(sum(r[name]["converged"] for r in rs)),
                       "stitch_err_median_mm": float(np.median([r[name]["stitch_err_mm"] for r in rs])),
                       "fk_err_median_mm": float(np.median([r[name]["fk_err_mm"] for r in rs])),
                       "time_stage_median_s": {k: float(np.median(v)) for k, v in stages.items()},
                       "wall_stage_median_s": {k: float(np.median(v)) for k, v in wall.items()}}
            # The whole registration: from reading the views to the result. The CT's surface is
            # extracted at planning time (`ugrt ct extract`, cached), so it is not counted.
            whole = [k for k in stages if k not in ("ct_surface", "total")]
            d[name]["registration_s"] = float(np.median([sum(r[name]["cpu_s"].get(k, 0.0) for k in whole) for r in rs]))
            d[name]["registration_wall_s"] = float(np.median(
                [sum(v for k, v in r[name]["timing_s"].items() if k in whole) for r in rs]))
        st = [s for r in rs for s in r["starts"]]
        if st:
            ok_u = [s["ugrt_tre_mm"] < 2.0 and s["ugrt_converged"] for s in st]
            silent = [s["ugrt_converged"] and s["ugrt_tre_mm"] >= 2.0 for s in st]
            d["starts"] = {"n": len(st), "ugrt_success": float(np.mean(ok_u)), "ugrt_silent_failures": int(sum(silent)),
                           "paper_n": int(sum("paper_tre_mm" in s for s in st)),
                           "paper_success": float(np.mean([s["paper_tre_mm"] < 2.0 for s in st if "paper_tre_mm" in s])),
                           "ugrt_align_cpu_s_median": float(np.median([s["ugrt_cpu_s"] for s in st])),
                           "paper_align_cpu_s_median": float(np.median([s["paper_cpu_s"] for s in st if "paper_cpu_s" in s]))}
        d["tre_ratio_paper_over_ugrt"] = d["paper"]["tre_tumour_median_mm"] / max(d["ugrt"]["tre_tumour_median_mm"], 1e-9)
        d["stitch_speedup_kiss_vs_fpfh"] = (d["paper"]["time_stage_median_s"].get("stitch", np.nan)
                                            / max(d["ugrt"]["time_stage_median_s"].get("stitch", np.nan), 1e-9))
        out[prof] = d
    return out


def print_table(summary: dict) -> None:
    load = os.getloadavg()[1]
    print("\nRegistration benchmark (phantom). Times are CPU seconds (OMP_NUM_THREADS=1); wall times on this\n"
          f"shared 2-core machine depend on its load (5-minute load average now {load:.1f}).\n")
    hdr = f"{'profile':8} {'pipeline':7} {'TRE tumour med/max mm':>22} {'TRE targets med/p95 mm':>23} {'conv':>5} " \
          f"{'stitch err mm':>13} {'stitch s':>8} {'reg CPU s':>9} {'reg wall s':>10}"
    print(hdr)
    print("-" * len(hdr))
    for prof, d in summary.items():
        for name in ("ugrt", "paper"):
            x = d[name]
            print(f"{prof:8} {name:7} {x['tre_tumour_median_mm']:10.3f} / {x['tre_tumour_max_mm']:7.3f}   "
                  f"{(x['tre_targets_median_mm'] or float('nan')):10.3f} / {(x['tre_targets_p95_mm'] or float('nan')):7.3f}   "
                  f"{x['converged']:3d}/{d['sessions']:<2d} {x['stitch_err_median_mm']:10.3f}   "
                  f"{x['time_stage_median_s'].get('stitch', float('nan')):8.2f} {x['registration_s']:9.2f} "
                  f"{x['registration_wall_s']:10.2f}")
        s = d.get("starts")
        if s:
            print(f"{prof:8} random starts: ugrt success {100 * s['ugrt_success']:.1f} % of {s['n']} "
                  f"(silent failures {s['ugrt_silent_failures']}), paper success {100 * s['paper_success']:.1f} % of {s['paper_n']}; "
                  f"align CPU s median ugrt {s['ugrt_align_cpu_s_median']:.2f}, paper {s['paper_align_cpu_s_median']:.2f}")
        print(f"{prof:8} TRE ratio paper/ugrt {d['tre_ratio_paper_over_ugrt']:.1f}x; "
              f"kiss-icp stitching {d['stitch_speedup_kiss_vs_fpfh']:.1f}x faster than pairwise FPFH+ICP")
        st = d["ugrt"]["time_stage_median_s"]
        print(f"{prof:8} ugrt stages (median CPU s): " + ", ".join(f"{k} {v:.2f}" for k, v in st.items()))
        st = d["paper"]["time_stage_median_s"]
        print(f"{prof:8} paper stages (median CPU s): " + ", ".join(f"{k} {v:.2f}" for k, v in st.items()))
    print()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("UGRT_BENCH_QUICK")))
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--starts", type=int, default=None, help="random starts in total per profile")
    ap.add_argument("--profiles", default=None, help="comma-separated: d435i,hard")
    ap.add_argument("--merge", nargs="*", default=None, help="only summarise these partial result files")
    a = ap.parse_args(argv)
    if a.merge is not None:
        rows = [r for f in a.merge for r in json.loads(Path(f).read_text())["rows"]]
        summary = summarise(rows)
        atomic_write_json(OUT, {"benchmark": "registration", "merged": a.merge, "summary": summary, "rows": rows,
                                "note": f"times are CPU seconds; 5-minute load average at the end {os.getloadavg()[1]:.1f}"})
        print_table(summary)
        print(f"wrote {OUT}")
        return 0
    seeds = a.seeds or (2 if a.quick else 10)
    profiles = (a.profiles or ("d435i" if a.quick else "d435i,hard")).split(",")
    total_starts = a.starts or (20 if a.quick else 200)
    per_session = int(np.ceil(total_starts / seeds))
    rng = np.random.default_rng(2024)
    rows = []
    partial = OUT.with_name(f"registration.partial.{'-'.join(profiles)}.json")
    for prof in profiles:
        for seed in range(seeds):
            t = time.perf_counter()
            rows.append(run_session(prof, seed, per_session, rng))
            r = rows[-1]
            print(f"{prof} seed {seed}: ugrt TRE {r['ugrt']['tre_tumour_mm']:.3f} mm, paper {r['paper']['tre_tumour_mm']:.3f} mm "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)
            atomic_write_json(partial, {"rows": rows})
    summary = summarise(rows)
    atomic_write_json(OUT, {"benchmark": "registration", "quick": a.quick, "seeds": seeds, "profiles": profiles,
                            "starts_per_session": per_session, "summary": summary, "rows": rows,
                            "note": f"times are CPU seconds; 5-minute load average at the end {os.getloadavg()[1]:.1f}"})
    print_table(summary)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
