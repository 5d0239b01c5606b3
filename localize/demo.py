"""`ugrt demo`: the whole method on the embedded phantom world, end to end.

phantom -> calibration (factor graph) -> scan + CT -> joint registration -> localisation
-> IK plan -> the simulated RM65-6F driven through the official Realman SDK -> evaluation.
Only `evaluate` opens truth/; every other stage reads the session folder alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..calib.pipeline import calibrate_session
from ..calib.result import write_calibration
from ..datasets.io import atomic_write_json
from ..datasets.phantom import PhantomConfig, make_phantom
from ..datasets.session import read_session
from ..datasets.truth import read_truth
from ..registration.result import write_registration
from ..robot.plan import Plan
from ..robot.planner import PlannerConfig
from ..robot.safety import SafetyGates
from ..robot.scene import load_scene
from ..robot.plan_inputs import write_plan_with_scene
from .evaluate import EvalConfig, Evaluation, evaluate_session
from .pipeline import LocalizeConfig, Localization, localize_session
from .planning import plan_localization
from .report import plot_errors, plot_model, write_report
from .slicer_export import write_slicer_export

Say = Callable[[str], None]


@dataclass
class DemoResult:
    evaluation: Evaluation
    localization: Localization
    timing_s: dict[str, float] = field(default_factory=dict)
    motions: int = 0
    plan: Plan | None = None     # the IK plan the arm was driven through (its clearances for the summary)


def run_demo(out_dir: Path, seed: int = 0, noise: str = "d435i", stage: Say = lambda s: None,
             say: Say = print, move_arm: bool = True, phantom: PhantomConfig | None = None,
             eval_config: EvalConfig | None = None) -> DemoResult:
    out_dir = Path(out_dir)
    timing: dict[str, float] = {}

    def lap(name: str, t0: float) -> None:
        timing[name] = time.perf_counter() - t0

    t = time.perf_counter()
    stage("phantom world")
    ph = make_phantom(out_dir, phantom or PhantomConfig(seed=seed, noise=noise))
    lap("phantom", t)

    session = read_session(ph.session_dir)       # the pipeline sees the session only

    t = time.perf_counter()
    stage("calibration (factor graph)")
    run = calibrate_session(session, method="graph")
    cal = run.calibration
    write_calibration(out_dir / "calibration.json", cal)
    lap("calibration", t)

    t = time.perf_counter()
    stage("joint registration + localisation")
    lc = LocalizeConfig()
    loc = localize_session(session, cal, lc, graph=run.graph, progress=stage)
    write_registration(out_dir / "registration.json", loc.registration.to_record())
    lap("localisation", t)

    t = time.perf_counter()
    stage("IK plan")
    # The demo plans every reachable target and names the others (plan.warnings), rather than
    # stopping the whole run at the first out-of-reach target; the uncertainty gates stay hard.
    gates = SafetyGates(allow_refused_targets=True)
    plan = plan_localization(loc, lc.T_flange_probe, gates, PlannerConfig(on_failure="mark"), robot=session.info.robot)
    write_plan_with_scene(out_dir / "plan.json", plan, loc.registration.scene_points_base())
    write_slicer_export(out_dir / "slicer", plan, loc.registration.scene_points_base())   # open with the CT in 3D Slicer
    refused = [t.name for t in plan.targets if not t.planned]
    if refused:
        say(f"not planned (see plan.json warnings): {', '.join(refused)}")
    lap("plan", t)

    motions = 0
    if move_arm:
        t = time.perf_counter()
        stage("driving the simulated arm (official SDK)")
        motions = _drive_simulated_arm(plan, gates, say, load_scene(out_dir / "plan_scene.ply"))
        lap("arm", t)

    t = time.perf_counter()
    stage("evaluation")
    truth = read_truth(ph.truth_dir)
    ev = evaluate_session(session, truth, cal, eval_config or EvalConfig(seed=seed), lc, full=loc, progress=stage, graph=run.graph)
    atomic_write_json(out_dir / "evaluation.json", ev.to_json())
    plot_errors(out_dir, ev)
    plot_model(out_dir / "model.png", loc)
    lap("evaluation", t)

    from .visualize import rerun_available, write_rrd
    if rerun_available():   # the optional viz extra: a recording of the run for the rerun viewer
        t = time.perf_counter()
        stage("rerun recording")
        rrd = write_rrd(out_dir / "run.rrd", loc, plan, session, truth)
        say(f"rerun recording: {rrd} (open with `rerun {rrd}`)")
        lap("recording", t)
    timing["total"] = float(sum(timing.values()))
    extra = "## Timing (s)\n\n| stage | s |\n|---|---|\n" + "\n".join(
        f"| {k} | {v:.2f} |" for k, v in timing.items()) + "\n"
    write_report(out_dir, ev, extra)
    return DemoResult(ev, loc, timing, motions, plan)


def _drive_simulated_arm(plan, gates: SafetyGates, say: Say, scene) -> int:
    from ..robot.motion import execute_plan
    from ..robot.realman import RealmanArm
    from ..robot.simulator import ArmSimulator

    # A faster-than-real-time clock keeps the demo short; the motion profile is the real one.
    with ArmSimulator(host="127.0.0.1", port=0, q0_rad=plan.start_joints_rad, time_scale=0.02) as sim:
        arm = RealmanArm.connect(sim.uri)
        try:
            # as `ugrt move` does: every motion measured again against the surface the plan names
            steps = execute_plan(plan, arm, gates, execute=True, out=lambda m: None, scene=scene)
        finally:
            arm.close()
        q_end = np.asarray(sim.completed[-1][1]) if sim.completed else None
    say(f"simulated arm: {len(steps)} motions executed through the official SDK"
        + (f", ended at {np.degrees(q_end).round(1).tolist()} deg" if q_end is not None else ""))
    return len(steps)
