"""`ugrt calib solve` and `ugrt calib plan`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..calib.pipeline import CalibConfig, calibrate_pose_pairs, calibrate_session
from ..calib.poses_io import read_pose_pairs
from ..calib.report import method_table, write_residual_png, write_ros_yaml
from ..calib.result import write_calibration
from ..datasets.io import FormatError
from ..datasets.session import MOUNTS, read_session
from .cli_app import calib_app, console, err_console


@calib_app.command("solve")
def solve(session: Path = typer.Argument(..., help="session folder, or a pose-pair file (.json/.yaml/.csv)"),
          method: str = typer.Option("graph", "--method", help="graph|tsai|park|horaud|andreff|daniilidis|shah|li|all"),
          mount: Optional[str] = typer.Option(None, "--mount", help="eye-in-hand|eye-to-hand (default: the session's)"),
          out: Path = typer.Option(Path("calibration.json"), "-o", "--out", help="calibration.json to write"),
          intrinsics: str = typer.Option("camera", "--intrinsics", help="camera (intrinsics.json) | calibrate (from the board images)"),
          refine_flange: bool = typer.Option(False, "--refine-flange", help="per-station flange poses under the repeatability prior"),
          no_depth: bool = typer.Option(False, "--no-depth", help="ignore depth images (no depth scale/offset)")) -> None:
    """Hand-eye calibration from ChArUco stations (or precomputed target poses), with covariance."""
    if mount is not None and mount not in MOUNTS:
        raise FormatError("--mount", None, f"expected one of {MOUNTS}, got {mount!r}")
    if intrinsics not in ("camera", "calibrate"):
        raise FormatError("--intrinsics", None, f"expected 'camera' or 'calibrate', got {intrinsics!r}")
    cfg = CalibConfig(calibrate_intrinsics=intrinsics == "calibrate")
    cfg.graph.refine_flange = refine_flange
    cfg.graph.use_depth = not no_depth
    if session.is_file():
        pairs, file_mount = read_pose_pairs(session)
        run = calibrate_pose_pairs(pairs, method, mount or file_mount or "eye-in-hand", cfg)
    else:
        with console.status("detecting boards and solving"):
            run = calibrate_session(read_session(session), method, mount, cfg)
    for w in run.warnings:
        err_console.print(f"[yellow]warning:[/] {w}", highlight=False, soft_wrap=True)
    cal = run.calibration
    write_calibration(out, cal)
    stem = out.with_suffix("")
    write_ros_yaml(stem.with_suffix(".yaml"), cal)
    write_residual_png(Path(f"{stem}_residuals.png"), cal)
    if method == "all" or len(run.methods) > 1:
        t = Table(title="hand-eye methods on the same stations")
        for c in ("method", "RMS px", "vs graph deg", "vs graph mm", "note"):
            t.add_column(c)
        for r in method_table(run.methods):
            t.add_row(*r)
        console.print(t)
    he = "T_flange_cam" if cal.mount == "eye-in-hand" else "T_base_cam"
    console.print(f"{cal.method}: {len(cal.stations_used)} stations, RMS {cal.rms_px:.3f} px")
    for s in run.sigmas:
        console.print(str(s), highlight=False)
    if "board_scale" in cal.extra:
        console.print(f"board scale {cal.extra['board_scale']:.5f} +- {cal.extra['board_scale_sigma']:.5f}")
    if "depth_sigma" in cal.extra:
        ds = cal.extra["depth_sigma"]
        console.print(f"depth scale {cal.depth_scale:.5f} +- {ds['scale']:.5f}, offset {cal.depth_offset_m * 1e3:.3f} "
                      f"+- {ds['offset_m'] * 1e3:.3f} mm")
    console.print(f"wrote {out} ({he}), {stem.with_suffix('.yaml')}, {stem}_residuals.png")
