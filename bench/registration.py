"""Registration benchmark: ugrt vs the paper's pipeline on the same phantom sessions.

    .venv/bin/python bench/registration.py            # full: d435i + hard, 10 seeds, 200 basin starts per profile, each pipeline
    .venv/bin/python bench/registration.py --quick    # 2 seeds, d435i, 20 starts each (or UGRT_BENCH_QUICK=1)

Per session (the phantom's default: 25 calibration stations, 8 views x 10 frames; cached under
/tmp/ugrt-bench-cache/registration/ with the calibration solved from it):
  - ugrt: weighted burst fusion, couch removal, kiss-icp stitching from FK, bounded FPFH/RANSAC +
    multistart, robust point-to-plane ICP, joint GTSAM graph with the hand-eye prior;
  - paper: best frame, Gaussian, DBSCAN per view, voxel, pairwise FPFH+RANSAC+ICP stitching,
    unbounded FPFH+RANSAC + point-to-point ICP.
Both get what a user has, nothing from the truth: the same calibration, solved from the session's
own calibration stations (`calibrate_session`, graph method: hand-eye, its covariance, intrinsics,
depth scale), the same CT model, and the room's nominal head direction (the phantom's supine set-up,
CT superior -> base -y, `R_BASE_BODY`; the per-seed set-up error is unknown to both).
The truth (the session's truth/ folder) is read only to score: TRE at the tumour centroid and the
skin targets, stitching and FK errors, the calibration's hand-eye error.
Random starts: a CONVERGENCE-BASIN TEST AROUND THE TRUTH, not a test of the pipeline's accuracy.
Each start is the true pose perturbed (rotation about the couch normal (vertical) +-45 deg, about
the other two axes +-15 deg, translation +-100 mm) - the only truth-derived input in this file.
The surface registration (coarse + fine) of each pipeline runs from it on the same stitched scan
(ugrt's body cloud of that session), both from the same starts, as many for each; scored by the same
rule for both: success = the alignment reports converged and TRE(tumour) < 2 mm; a "silent failure"
is converged with TRE >= 2 mm; "flagged" = reported not converged (a failure, never a success).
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

from ugrt.calib.pipeline import calibrate_session
from ugrt.calib.result import read_calibration, write_calibration
from ugrt.datasets.io import atomic_write_json
from ugrt.datasets.session import read_session
from ugrt.datasets.truth import read_truth
from ugrt.registration.alignment import AlignConfig, align_ct_to_scan
from ugrt.registration.ct_surface import extract_ct_model
from ugrt.registration.pipeline import RegistrationConfig, register_session
from ugrt.robot.transforms import apply_T, make_T, pose_error, rot_x, rot_y, rot_z

CACHE = Path(os.environ.get("UGRT_BENCH_CACHE", "/tmp/ugrt-bench-cache")) / "registration"
OUT = Path(__file__).resolve().parent / "results" / "registration.json"


def session_dir(profile: str, seed: int) -> Path:
    """The phantom's default session (25 calibration stations, 8 views x 10 frames), cached."""
    from ugrt.datasets.phantom import PhantomConfig, make_phantom

    cfg = PhantomConfig(seed=seed, n_views=8, frames_per_view=10, noise=profile)
    out = CACHE / f"{profile}-s{seed}-st{cfg.n_stations}"
    t0 = time.time()
    while out.exists() and not (out / "truth" / "truth.json").exists() and time.time() - t0 < 900:
        time.sleep(5)  # another process is writing this session
    if not (out / "truth" / "truth.json").exists():
        make_phantom(out, cfg)
    return out


def session_calibration(root: Path, session) -> tuple:
    """What a user would hand to `ugrt register`: `ugrt calib` on the session's own stations
    (graph method), cached beside the session as calibration.json. Returns (calibration, solve s or None)."""
    path = root / "calibration.json"
    if path.exists():
        return read_calibration(path), None
    t0 = time.perf_counter()
    cal = calibrate_session(session, method="graph").calibration
    dt = time.perf_counter() - t0
    write_calibration(path, cal)
    return read_calibration(path), dt   # as read back, so a cached and a fresh run hand on the same thing


def nominal_head() -> tuple[float, float, float]:
    """The room's set-up, known without the truth: the patient lies supine with the head along base -y
    (the phantom's nominal orientation, CT superior = R_BASE_BODY's third column). The per-seed set-up
    error (a few degrees) is not known, as on a real couch."""
    from ugrt.datasets.phantom import R_BASE_BODY

    return tuple(float(x) for x in R_BASE_BODY[:, 2])


def tre_mm(T_est: np.ndarray, T_ref: np.ndarray, p_ct: np.ndarray) -> np.ndarray:
    p = np.atleast_2d(p_ct)
    return 1e3 * np.linalg.norm(apply_T(T_est, p) - apply_T(T_ref, p), axis=1)


def random_start(T_true: np.ndarray, centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A perturbation of the TRUE pose (convergence-basin test): the only truth-derived input."""
    R = rot_z(np.radians(rng.uniform(-45, 45))) @ rot_x(np.radians(rng.uniform(-15, 15))) @ rot_y(np.radians(rng.uniform(-15, 15)))
    P = make_T(np.eye(3), centre) @ make_T(R, rng.uniform(-0.1, 0.1, 3)) @ make_T(np.eye(3), -centre)
    return P @ T_true


def view_errors_mm(T_base_cam: list[np.ndarray], T_true: list[np.ndarray], at_cam=np.array([0.0, 0.0, 0.45])) -> list[float]:
    return [float(1e3 * np.linalg.norm(apply_T(A, at_cam[None]) - apply_T(B, at_cam[None]))) for A, B in zip(T_base_cam, T_true)]


def run_session(profile: str, seed: int, n_starts: int, rng: np.random.Generator) -> dict:
    root = session_dir(profile, seed)
    s = read_session(root / "session")
    cal, t_cal = session_calibration(root, s)   # both pipelines get this one calibration
    t0 = time.perf_counter()
    ct = extract_ct_model(s.ct.volume, s.ct.labels, s.ct.labels_names, s.ct.targets)
    t_ct = time.perf_counter() - t0
    head = nominal_head()
    tr = read_truth(root / "truth")   # from here on: scoring only
    targets_ct = np.array([t.ct_m for t in tr.targets]) if tr.targets else np.zeros((0, 3))
    T_true_cam = [T @ tr.T_flange_cam for T in tr.views_T_base_flange]
    he_rot, he_pos = pose_error(cal.T_flange_cam, tr.T_flange_cam)
    row = {"profile": profile, "seed": seed, "ct_extract_s": t_ct, "n_ct_points": int(len(ct.points_ct)),
           "head_base": list(head),
           "calibration": {"method": cal.method, "stations_used": len(cal.stations_used), "rms_px": cal.rms_px,
                           "solve_s": t_cal, "handeye_err_deg": float(np.degrees(he_rot)),
                           "handeye_err_mm": 1e3 * he_pos}}
    for name, cfg in (("ugrt", RegistrationConfig(raise_on_failure=False, head_base=head)),
                      ("paper", dataclasses.replace(RegistrationConfig.paper(), raise_on_failure=False, head_base=head))):
        r = register_session(s, cal, cfg, ct_model=ct)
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
    # Convergence-basin test around the truth: both alignments (coarse + fine) from the same perturbed
    # true poses, on the same scan (ugrt's body cloud, from the calibrated hand-eye). The perturbed
    # start is the only truth-derived input; the truth otherwise only scores.
    centre = tr.T_base_ct[:3, :3] @ tr.tumor_ct_m + tr.T_base_ct[:3, 3]
    starts = []
    for k in range(n_starts):
        S = random_start(tr.T_base_ct, centre, rng)
        row_s = {}
        # the paper's RANSAC gets its own seed per start (its unbounded search barely depends on the start)
        for name, acfg in (("ugrt", AlignConfig()), ("paper", dataclasses.replace(AlignConfig.paper(), seed=k))):
            c0 = time.process_time()
            a = align_ct_to_scan(body, ct, S, acfg)
            row_s.update({f"{name}_tre_mm": float(tre_mm(a.T_base_ct, tr.T_base_ct, tr.tumor_ct_m)[0]),
                          f"{name}_converged": bool(a.converged), f"{name}_cpu_s": time.process_time() - c0})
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
            # one rule for both: success = reported converged and TRE < 2 mm
            d["starts"] = {"test": "convergence basin around the true pose (starts = perturbed truth)"}
            for name in ("ugrt", "paper"):
                sn = [s for s in st if f"{name}_tre_mm" in s]
                conv = np.array([s[f"{name}_converged"] for s in sn], bool)
                good = np.array([s[f"{name}_tre_mm"] < 2.0 for s in sn], bool)
                d["starts"][name] = {"n": len(sn), "success": float(np.mean(conv & good)),
                                     "silent_failures": int(np.sum(conv & ~good)),
                                     "flagged": int(np.sum(~conv)), "flagged_but_tre_ok": int(np.sum(~conv & good)),
                                     "align_cpu_s_median": float(np.median([s[f"{name}_cpu_s"] for s in sn]))}
        if all("calibration" in r for r in rs):   # rows of older partial files have none
            d["calibration"] = {"handeye_err_deg_median": float(np.median([r["calibration"]["handeye_err_deg"] for r in rs])),
                                "handeye_err_mm_median": float(np.median([r["calibration"]["handeye_err_mm"] for r in rs])),
                                "head_base": rs[0]["head_base"]}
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
            print(f"{prof:8} convergence basin around the TRUE pose (random perturbed-truth starts; success = "
                  "converged and TRE < 2 mm, both):")
            for name in ("ugrt", "paper"):
                x = s[name]
                print(f"{prof:8}   {name:5} success {100 * x['success']:5.1f} % of {x['n']} starts "
                      f"(silent failures {x['silent_failures']}, flagged not converged {x['flagged']}, "
                      f"of which TRE < 2 mm {x['flagged_but_tre_ok']}); align CPU s median {x['align_cpu_s_median']:.2f}")
        c = d.get("calibration")
        if c:
            print(f"{prof:8} calibration given to both (graph, from the session's stations): hand-eye error vs truth "
                  f"median {c['handeye_err_deg_median']:.4f} deg / {c['handeye_err_mm_median']:.3f} mm; "
                  f"head direction {c['head_base']} (nominal set-up)")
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
    ap.add_argument("--starts", type=int, default=None, help="random starts in total per profile (each pipeline)")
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
