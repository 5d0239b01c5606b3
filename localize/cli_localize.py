"""`ugrt localize`, `ugrt evaluate` and `ugrt demo`."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import typer
from rich.table import Table

from .cli_app import app, console, number_option, print_plan_warnings
from .cli_registration import HEADS


@contextmanager
def _stages(first: str) -> Iterator:
    """One spinner across every stage of a run; yields a callback that names the current stage."""
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console,
                  transient=True) as bar:
        task = bar.add_task(first, total=None)
        yield lambda stage: bar.update(task, description=stage)


def _summary(loc, plan=None) -> Table:
    from .uncertainty import sigma_mm

    tab = Table(title="Localisation in the robot base frame")
    for col in ("point", "x (mm)", "y (mm)", "z (mm)", "sigma xyz (mm)", "95 % radius (mm)", "clearance (mm)"):
        tab.add_column(col, justify="right")
    pts = ([loc.tumor] if loc.tumor is not None else []) + list(loc.targets)
    clear = {t.name: t.min_clearance_m for t in plan.targets} if plan is not None else {}
    for p in pts:
        c = clear.get(p.name)
        tab.add_row(p.name, *(f"{v * 1e3:.2f}" for v in p.base_m), " ".join(f"{v:.2f}" for v in sigma_mm(p.cov_m2)),
                    f"{p.radius95_m * 1e3:.2f}", "-" if c is None else f"{c * 1e3:.1f}")
    return tab


def _fusion_pool():
    """Where the scan's views decode and fuse while this process loads the pipeline's modules.

    A forked process: in threads they would wait on the importing thread's GIL at every NumPy
    call. Forked now, before this command starts any thread; threads where fork does not exist.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

    try:
        return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"))
    except ValueError:
        return ThreadPoolExecutor(max_workers=2, thread_name_prefix="ugrt-fuse")


@app.command("localize")
def localize(session: Path = typer.Argument(..., help="treatment session: scan/ and ct/ (calib/ too for a joint solve)"),
             calibration: Path = typer.Option(..., "--calibration", "-c", help="calibration.json"),
             targets: Optional[Path] = typer.Option(None, "--targets", help="skin targets (.mrk.json or .fcsv)"),
             output: Path = typer.Option(Path("plan.json"), "-o", "--output"),
             head: Optional[str] = typer.Option(None, "--head", help="patient head direction in the base frame "
                                                "(+x, -x, +y, -y; the room's set-up): one set-up start, not four"),
             gate_mm: float = typer.Option(2.0, "--gate-mm", help="refuse when a target's 95 % radius exceeds this"),
             no_ik: bool = typer.Option(False, "--no-ik", help="targets and probe axes only; plan the IK later with `ugrt plan`"),
             room: Optional[Path] = typer.Option(None, "--room", help="the room's fixed obstacles (the whole couch, a "
                                                 "gantry) in the base frame, measured once: a PLY mesh or cloud, metres; "
                                                 "planned around and kept in the plan's scene"),
             collision: Optional[Path] = typer.Option(None, "--collision", help="capsule file of the arm and probe "
                                                      "(default: the packaged RM65-6F model; plan.json names it for `ugrt move`)"),
             no_ct_cache: bool = typer.Option(False, "--no-ct-cache", help="extract the CT surface afresh instead of "
                                              "using the per-CT cache ($UGRT_CACHE_DIR or ~/.cache/ugrt/ct)"),
             rrd: Optional[Path] = typer.Option(None, "--rrd", help="also write a rerun recording (.rrd) of the run "
                                                                   "(needs the viz extra: rerun-sdk)"),
             slicer: Optional[Path] = typer.Option(None, "--slicer", help="also write a folder for 3D Slicer: the scan, "
                                                   "targets, 95 % ellipsoids and T_base_ct in the CT's space (LPS, mm)")) -> None:
    """Tumour and skin targets in the base frame with covariances, probe poses and the IK plan -> plan.json."""
    import time

    from ..calib.result import read_calibration
    from ..datasets.session import read_session

    if head is not None and head not in HEADS:
        raise typer.BadParameter(f"--head must be one of {sorted(HEADS)}")
    number_option("--gate-mm", gate_mm, positive=True)   # a NaN gate would pass every target
    if rrd is not None:
        from .visualize import INSTALL_HINT, VisualizationUnavailable, rerun_available
        if not rerun_available():   # say so before minutes of work, not after
            raise VisualizationUnavailable(f"--rrd: {INSTALL_HINT}")
    if slicer is not None:   # a file, a folder ugrt did not write, or one holding -o / --rrd: refused before minutes of work
        from .slicer_export import check_slicer_dir
        check_slicer_dir(slicer, {"the plan (-o)": output, "the rerun recording (--rrd)": rrd,
                                  # named as write_plan_with_scene names it
                                  "the plan's scene (-o)": output.with_name(output.stem + "_scene.ply")})
    from ..robot.collision import head_reach_m, load_collision_model
    arm_geometry = None if collision is None else load_collision_model(collision)   # a bad file fails first
    if room is not None and no_ik:   # `ugrt plan --scene` plans later, against the file it is given
        from ..datasets.io import FormatError
        raise FormatError("--room", None, "goes with the IK plan: leave out --no-ik, or merge the room into "
                                          "the scene you give `ugrt plan --scene`")
    room_obstacles = None
    if room is not None:
        from ..robot.room import load_room
        room_obstacles = load_room(room)
    if output.is_dir():   # refused now, not when the plan is written after the whole run
        raise IsADirectoryError(21, "is a directory (-o names the plan file to write)", str(output))
    cal = read_calibration(calibration)
    s = read_session(session)
    robot = s.info.robot   # the IK plans with this arm's kinematics, never another's
    if not no_ik:
        from ..robot.kinematics import MODELS
        if robot not in MODELS:
            from ..datasets.io import FormatError
            named = f"not {robot!r}" if robot else "and the session names no arm"
            raise FormatError(s.root / "session.json", "robot", f"ugrt has kinematics for {', '.join(sorted(MODELS))}, "
                                                                  f"{named}: localise with --no-ik")
    if targets is not None:
        from ..datasets.markups import read_markups
        read_markups(targets)   # a missing or malformed file fails first
    from ..registration.intrinsics_check import calibration_intrinsics
    from ..registration.rgbd import prefetch_fused_views
    intrinsics = calibration_intrinsics(cal, s)   # another camera's calibration is refused before any work
    decoder = _fusion_pool()
    try:
        if intrinsics is not None:
            prefetch_fused_views(s, intrinsics, decoder)
        from ..robot.plan import write_plan
        from ..robot.planner import PlannerConfig
        from ..robot.safety import SafetyGates
        from .pipeline import LocalizeConfig, localize_session
        from .planning import localization_to_plan, plan_localization

        cfg = LocalizeConfig()   # the radius gate is SafetyGates', below
        cfg.registration.ct_cache = not no_ct_cache
        cfg.registration.head_base = HEADS[head] if head else None
        # A target the IK cannot reach safely is marked refused, not the end of the run: the plan
        # keeps the others, and `ugrt move` takes it only with --skip-refused.
        reach = None if arm_geometry is None else head_reach_m(arm_geometry, cfg.T_flange_probe)
        gates = SafetyGates(max_target_radius95_m=gate_mm / 1000.0, allow_refused_targets=True,
                            probe_head_reach_m=reach)
        t0 = time.perf_counter()
        with _stages("localising") as stage:
            loc = localize_session(s, cal, cfg, targets_path=targets, progress=stage)
            stage("IK plan")
            if no_ik:
                plan = localization_to_plan(loc, cfg.T_flange_probe, robot)
            else:
                # the planner lists each refusal in plan.warnings; print_plan_warnings adds the hint
                plan = plan_localization(loc, cfg.T_flange_probe, gates,
                                         PlannerConfig(on_failure="mark", collision_file=collision), robot=robot,
                                         room=room_obstacles)
        plan.timing_s["total"] = time.perf_counter() - t0
    finally:
        # waits at most for the view in hand: a helper left behind would outlive the command
        decoder.shutdown(wait=True, cancel_futures=True)
    if no_ik:
        # Still refuse to hand on targets whose uncertainty fails the gate.
        bad = [t.name for t in loc.targets if t.radius95_m > gates.max_target_radius95_m]
        if bad:
            from ..robot.errors import SafetyError
            raise SafetyError(f"targets {bad} exceed the {gate_mm} mm 95 % radius gate; nothing written")
    if no_ik:
        write_plan(output, plan)
    else:       # with the surface it was planned against, for `ugrt move` to measure again
        from ..robot.plan_inputs import write_plan_with_scene
        from .planning import planning_scene_points
        write_plan_with_scene(output, plan, planning_scene_points(loc, room_obstacles))
    if rrd is not None:
        from .visualize import write_rrd
        write_rrd(rrd, loc, plan, s)
        console.print(f"rerun recording -> {rrd}")
    if slicer is not None:   # the camera's surface, not the room's obstacles: only it checks the registration
        from .slicer_export import write_slicer_export
        write_slicer_export(slicer, plan, loc.registration.scene_points_base())
        console.print(f"3D Slicer files (CT space, LPS, mm) -> {slicer}/ (see its README.txt)")
    console.print(_summary(loc, None if no_ik else plan))
    print_plan_warnings(plan)
    console.print(f"registration fitness {loc.registration.fitness:.3f}, rmse {loc.registration.rmse_m * 1e3:.2f} mm; "
                  f"{plan.timing_s['total']:.2f} s -> {output}")


@app.command("evaluate")
def evaluate(session: Path = typer.Argument(..., help="synthetic session folder"),
             truth: Path = typer.Option(..., "--truth", help="its truth/ folder"),
             calibration: Optional[Path] = typer.Option(None, "--calibration", "-c",
                                                        help="calibration.json (default: solve the session's calib/)"),
             out: Path = typer.Option(Path("."), "-o", "--out", help="folder for evaluation.json, report.md and plots"),
             seed: int = typer.Option(0, "--seed")) -> None:
    """The paper's protocol against ground truth: repeat and random positioning, probe axis, 95 % coverage."""
    from ..calib.pipeline import calibrate_session
    from ..calib.result import read_calibration
    from ..datasets.io import atomic_write_json
    from ..datasets.session import read_session
    from ..datasets.truth import read_truth
    from .evaluate import EvalConfig, check_truth_of_session, evaluate_session
    from .report import markdown_tables, plot_errors, write_report

    s = read_session(session)
    tr = read_truth(truth)
    check_truth_of_session(s, tr)   # before the calibration solve, not after the evaluation
    with _stages("evaluating") as stage:
        if calibration is not None:
            cal = read_calibration(calibration)
        else:
            stage("calibration")
            cal = calibrate_session(s).calibration
        ev = evaluate_session(s, tr, cal, EvalConfig(seed=seed), progress=stage)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "evaluation.json", ev.to_json())
    write_report(out, ev)
    plot_errors(out, ev)
    console.print(markdown_tables(ev), markup=False, highlight=False)


@app.command("demo")
def demo(out: Path = typer.Option(Path("demo-out"), "--out", help="folder for the session, truth and every output"),
         seed: int = typer.Option(0, "--seed"),
         noise: str = typer.Option("d435i", "--noise", help="ideal, d435i or hard"),
         no_arm: bool = typer.Option(False, "--no-arm", help="skip driving the simulated arm")) -> None:
    """Phantom -> calibrate -> scan -> CT -> register -> localise -> plan -> move the simulated arm -> evaluate."""
    from .demo import run_demo
    from .report import markdown_tables

    from .slicer_export import check_slicer_dir
    check_slicer_dir(out / "slicer")   # refused before the demo's work, not after it
    with _stages("demo") as stage:
        res = run_demo(out, seed=seed, noise=noise, stage=stage, say=console.print, move_arm=not no_arm)
    console.print(_summary(res.localization, res.plan))
    console.print(markdown_tables(res.evaluation), markup=False, highlight=False)
    tab = Table(title="Timing")
    tab.add_column("stage")
    tab.add_column("s", justify="right")
    for k, v in res.timing_s.items():
        tab.add_row(k, f"{v:.2f}")
    console.print(tab)
    console.print(f"outputs in {out}/: session/, truth/, calibration.json, registration.json, plan.json, "
                  "plan_scene.ply (the surface it was planned against), "
                  "evaluation.json, report.md, *.png, slicer/ (for 3D Slicer, on the CT)")
