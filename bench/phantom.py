"""Benchmark: time and peak memory to generate the phantom session; station IK vs scipy.

    .venv/bin/python bench/phantom.py           # full: the default session (25 stations, 8 views x 10 frames, CT)
    .venv/bin/python bench/phantom.py --quick   # PhantomConfig.small() (or UGRT_BENCH_QUICK=1)

1. Generation: each configuration runs in a fresh subprocess, so its peak resident memory
   (ru_maxrss) is its own; wall time, CPU time (all threads) and the per-step split are
   reported. Target (issue 2): default session <= 30 s and <= 2 GiB on 2 cores.
2. Placement IK: the phantom's batched Levenberg-Marquardt (`ugrt.robot.ik_numeric.solve_ik`)
   against what a user would otherwise write, `scipy.optimize.least_squares` (trf, bounds) run
   seed by seed, on the same flange targets (the default session's true station poses) from the
   same seeds: time per solve and success rate (1 um / 1e-5 rad, within limits).
Timing is wall-clock on a shared 2-core machine that other jobs load: noisy. CPU time is the
steadier number; compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent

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


def ik_comparison(truth_dir: Path, n_max: int) -> list[dict]:
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from ugrt.datasets.truth import read_truth
    from ugrt.datasets.phantom_stations import IK_SEEDS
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

    rows = []
    for name, fn in (("ugrt batched LM", lambda T: solve_ik(RM65_6F, T, IK_SEEDS).q), ("scipy least_squares", scipy_ik)):
        t0 = time.perf_counter()
        qs = [fn(T) for T in targets]
        dt = time.perf_counter() - t0
        rows.append({"solver": name, "targets": len(targets), "ms_per_solve": 1000 * dt / len(targets),
                     "success": float(np.mean([ok(q, T) for q, T in zip(qs, targets)]))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("UGRT_BENCH_QUICK")))
    args = ap.parse_args()
    runs = [("small", {"small": {"seed": 0}})]
    if not args.quick:
        runs.append(("default", {"cfg": {"seed": 0}}))
        runs.append(("default-hard", {"cfg": {"seed": 1, "noise": "hard"}}))
    results = []
    for name, kw in runs:
        print(f"generating '{name}' ...", flush=True)
        results.append(run_generation(name, kw))
    ik = ik_comparison(Path(results[-1]["out"]) / "truth", 25)
    load = os.getloadavg()[0]

    print(f"\nphantom generation (load average {load:.1f} on {os.cpu_count()} cores: timings are noisy)")
    print(f"{'config':<14}{'stations':>9}{'views':>6}{'wall s':>9}{'cpu s':>8}{'peak MiB':>10}{'session MiB':>13}  target")
    for r in results:
        target = "<= 30 s, <= 2048 MiB" if r["name"].startswith("default") else ""
        print(f"{r['name']:<14}{r['stations']:>9}{r['views']:>6}{r['wall_s']:>9.1f}{r['cpu_s']:>8.1f}"
              f"{r['peak_rss_mib']:>10.0f}{r['session_mib']:>13.1f}  {target}")
    print("\nsteps (s, wall): " + "; ".join(f"{r['name']}: " + ", ".join(f"{k} {v:.1f}" for k, v in r["steps_s"].items())
                                     for r in results))
    print(f"\nstation IK on the same {ik[0]['targets']} flange targets, same 8 seeds")
    print(f"{'solver':<22}{'ms/solve':>10}{'success':>9}")
    for r in ik:
        print(f"{r['solver']:<22}{r['ms_per_solve']:>10.1f}{r['success']:>9.0%}")
    from ugrt.datasets.io import atomic_write_json

    atomic_write_json(ROOT / "results" / "phantom.json",
                      {"quick": args.quick, "load_average": load, "cpu_count": os.cpu_count(),
                       "generation": [{k: v for k, v in r.items() if k != "out"} for r in results], "ik": ik})
    print(f"\nwrote {ROOT / 'results' / 'phantom.json'}")


if __name__ == "__main__":
    main()
