"""Benchmark: time and peak memory to generate the phantom session; station IK vs scipy.

    .venv/bin/python bench/phantom.py           # full: small + the default session (25 stations, 8 views x
                                                #   10 frames, CT, seed 0, d435i) + default-hard (seed 1), 3 runs each
    .venv/bin/python bench/phantom.py --quick   # PhantomConfig.small() only, 3 runs (or UGRT_BENCH_QUICK=1)
    .venv/bin/python bench/phantom.py --runs N  # runs per configuration

1. Generation: each run of each configuration is a fresh subprocess, so its peak resident memory
   (ru_maxrss) is its own; wall time (median and range over the runs), CPU time (all threads), peak
   memory (max over the runs) and the per-step split (median) are reported. Target (issue 2): the
   default session <= 30 s wall and <= 2 GiB on 2 cores; the verdict (PASS / FAIL) is computed from
   the measured median wall time and max peak memory, for each `default*` configuration. Quick mode
   generates only the small session, to which the target does not apply: no verdict there.
2. Placement IK: what the phantom really uses to place its stations and views -- the closed-form
   `ugrt.robot.analytic_ik.ik_all` as `datasets/phantom_stations.reach` calls it (all 8 branches,
   the in-limits one nearest the preferred postures IK_SEEDS; the collision check is left out here,
   as the baseline has none) -- against what a user would otherwise write,
   `scipy.optimize.least_squares` (trf, bounds) run seed by seed from IK_SEEDS. The numeric batched
   Levenberg-Marquardt `ugrt.robot.ik_numeric.solve_ik` (used by calib/planner.py, not by the
   phantom) is listed as a third row for context. Targets: the true station flange poses of the
   default session (seed 0, d435i) in full mode, of the small session (seed 0) in quick mode; the
   table and JSON name the session. Time per solve and success rate (1 um / 1e-5 rad, within the
   2 deg joint margins).
Timing is wall-clock on a shared 2-core machine that other jobs load: noisy. CPU time is the
steadier number; compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
TARGET_WALL_S = 30.0       # issue 2: the default session on 2 cores
TARGET_PEAK_MIB = 2048.0

CHILD = r"""
import json, resource, sys, time
from ugrt.datasets.phantom import PhantomConfig, make_phantom
kw = json.loads(sys.argv[2])
cfg = PhantomConfig.small(**kw["small"]) if kw.get("small") is not None else PhantomConfig(**kw["cfg"])
w0, c0 = time.perf_counter(), time.process_time()
res = make_phantom(sys.argv[1], cfg)
wall, cpu = time.perf_counter() - w0, time.process_time() - c0
size = sum(p.stat().st_size for p in res.session_dir.rglob('*') if p.is_file())
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "steps_s": res.timing_s, "session_mib": size / 2**20,
                  "stations": len(res.truth.stations_T_base_flange), "views": len(res.truth.views_T_base_flange)}))
"""


def run_generation(name: str, kw: dict) -> dict:
    out = tempfile.mkdtemp(prefix=f"ugrt-bench-phantom-{name}-")
    p = subprocess.run([sys.executable, "-c", CHILD, out, json.dumps(kw)], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"generation '{name}' failed:\n{p.stderr[-3000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    r["name"], r["out"] = name, out
    return r


def summarise_generation(name: str, runs: list[dict]) -> dict:
    wall = [r["wall_s"] for r in runs]
    d = {"name": name, "runs": len(runs), "wall_s": float(np.median(wall)), "wall_s_min": min(wall),
         "wall_s_max": max(wall), "cpu_s": float(np.median([r["cpu_s"] for r in runs])),
         "peak_rss_mib": max(r["peak_rss_mib"] for r in runs),
         "steps_s": {k: float(np.median([r["steps_s"].get(k, np.nan) for r in runs])) for k in runs[0]["steps_s"]},
         "session_mib": runs[0]["session_mib"], "stations": runs[0]["stations"], "views": runs[0]["views"],
         "wall_s_each": wall, "peak_rss_mib_each": [r["peak_rss_mib"] for r in runs]}
    if name.startswith("default"):
        d["target"] = {"wall_s_max": TARGET_WALL_S, "peak_mib_max": TARGET_PEAK_MIB,
                       "wall_ok": d["wall_s"] <= TARGET_WALL_S, "memory_ok": d["peak_rss_mib"] <= TARGET_PEAK_MIB}
        d["target"]["verdict"] = "PASS" if d["target"]["wall_ok"] and d["target"]["memory_ok"] else "FAIL"
    return d


def ik_comparison(truth_dir: Path, n_max: int) -> list[dict]:
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from ugrt.datasets.truth import read_truth
    from ugrt.datasets.phantom_stations import IK_SEEDS, Obstacles, reach
    from ugrt.robot.ik_numeric import solve_ik
    from ugrt.robot.kinematics import RM65_6F, fk, jacobian
    from ugrt.robot.transforms import pose_error

    targets = read_truth(truth_dir).stations_T_base_flange[:n_max]
    margin = np.radians(2.0)
    lo, hi = RM65_6F.lower_rad + margin, RM65_6F.upper_rad - margin

    def ok(q, T):
        rot, pos = pose_error(fk(RM65_6F, q), T)
        return pos <= 1e-6 and rot <= 1e-5 and bool(RM65_6F.within_limits(q, margin - 1e-9))

    def scipy_ik(T):
        w = 0.2

        def res(q):
            Tq = fk(RM65_6F, q)
            return np.concatenate([Tq[:3, 3] - T[:3, 3], -w * Rotation.from_matrix(T[:3, :3] @ Tq[:3, :3].T).as_rotvec()])

        def jac(q):
            J = jacobian(RM65_6F, q).copy()
            J[3:] *= w
            return J

        for q0 in IK_SEEDS:
            s = least_squares(res, np.clip(q0, lo + 1e-9, hi - 1e-9), jac=jac, bounds=(lo, hi), method="trf",
                              xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
            if ok(s.x, T):
                return s.x
        return s.x

    free = Obstacles(lambda p: np.zeros(len(np.atleast_2d(p)), bool))   # no collision check (scipy has none)

    def phantom_ik(T):
        q = reach(RM65_6F, T, free, None, margin_rad=margin)
        return q if q is not None else np.full(6, np.nan)

    rows = []
    for name, used_by, fn in (("ugrt closed-form ik_all", "phantom (phantom_stations.reach)", phantom_ik),
                              ("scipy least_squares", "baseline", scipy_ik),
                              ("ugrt batched LM", "calib/planner.py (not the phantom)",
                               lambda T: solve_ik(RM65_6F, T, IK_SEEDS).q)):
        t0 = time.perf_counter()
        qs = [fn(T) for T in targets]
        dt = time.perf_counter() - t0
        rows.append({"solver": name, "used_by": used_by, "targets": len(targets), "ms_per_solve": 1000 * dt / len(targets),
                     "success": float(np.mean([bool(np.all(np.isfinite(q))) and ok(q, T) for q, T in zip(qs, targets)]))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("UGRT_BENCH_QUICK")))
    ap.add_argument("--runs", type=int, default=3, help="generation runs per configuration (default 3)")
    args = ap.parse_args()
    configs = [("small", {"small": {"seed": 0}})]
    if not args.quick:
        configs.append(("default", {"cfg": {"seed": 0}}))
        configs.append(("default-hard", {"cfg": {"seed": 1, "noise": "hard"}}))
    # IK targets: the default session's stations (full mode), else the small session's
    ik_name = "default" if not args.quick else "small"
    results, ik = [], None
    for name, kw in configs:
        runs = []
        for k in range(max(1, args.runs)):
            print(f"generating '{name}' (run {k + 1}/{max(1, args.runs)}) ...", flush=True)
            r = run_generation(name, kw)
            if name == ik_name and ik is None:
                ik = ik_comparison(Path(r["out"]) / "truth", 25)
                cfg = {"seed": 0, "noise": "d435i", **kw.get("cfg", {}), **(kw.get("small") or {})}
                ik_session = f"{name} (seed {cfg['seed']}, {cfg['noise']}, {r['stations']} stations)"
            shutil.rmtree(r.pop("out"), ignore_errors=True)   # only this script's own temporary folder
            runs.append(r)
        results.append(summarise_generation(name, runs))
    load = os.getloadavg()[0]

    print(f"\nphantom generation, {results[0]['runs']} run(s) per configuration (load average {load:.1f} on "
          f"{os.cpu_count()} cores: timings are noisy)")
    print(f"{'config':<14}{'stations':>9}{'views':>6}{'wall s med':>11}{'(min-max)':>14}{'cpu s':>8}{'peak MiB':>10}"
          f"{'session MiB':>13}  target (<= {TARGET_WALL_S:.0f} s wall, <= {TARGET_PEAK_MIB:.0f} MiB)")
    for r in results:
        t = r.get("target")
        verdict = (f"{t['verdict']} (wall {'ok' if t['wall_ok'] else 'over'}, memory {'ok' if t['memory_ok'] else 'over'})"
                   if t else "n/a (target is for the default session)")
        span = f"({r['wall_s_min']:.1f}-{r['wall_s_max']:.1f})"
        print(f"{r['name']:<14}{r['stations']:>9}{r['views']:>6}{r['wall_s']:>11.1f}{span:>14}"
              f"{r['cpu_s']:>8.1f}{r['peak_rss_mib']:>10.0f}{r['session_mib']:>13.1f}  {verdict}")
    print("\nsteps (s, wall, median): " + "; ".join(f"{r['name']}: " + ", ".join(f"{k} {v:.1f}" for k, v in r["steps_s"].items())
                                             for r in results))
    print(f"\nstation IK on the same {ik[0]['targets']} flange targets (true stations of the {ik_session} session), "
          "same 8 preferred postures / seeds")
    print(f"{'solver':<26}{'ms/solve':>10}{'success':>9}  used by")
    for r in ik:
        print(f"{r['solver']:<26}{r['ms_per_solve']:>10.2f}{r['success']:>9.0%}  {r['used_by']}")
    from ugrt.datasets.io import atomic_write_json

    atomic_write_json(ROOT / "results" / "phantom.json",
                      {"quick": args.quick, "runs_per_config": max(1, args.runs), "load_average": load,
                       "cpu_count": os.cpu_count(), "generation": results,
                       "ik_targets_session": ik_session, "ik": ik})
    print(f"\nwrote {ROOT / 'results' / 'phantom.json'}")


if __name__ == "__main__":
    main()
