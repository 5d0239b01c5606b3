"""The localisation pipeline end to end on a small phantom: a session copy without truth/, refusals, the demo.

One session-scoped phantom; truth is read only here, in the test, never by the pipeline.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ugrt.calib.pipeline import calibrate_session
from ugrt.calib.result import Calibration, write_calibration
from ugrt.datasets.phantom import PhantomConfig, PhantomResult, make_phantom
from ugrt.datasets.session import Session, read_session
from ugrt.datasets.truth import Truth, read_truth
from ugrt.localize.pipeline import LocalizeConfig, Localization, localize_session
from ugrt.localize.planning import plan_localization
from ugrt.robot.errors import SafetyError, UgrtError
from ugrt.robot.gaussian import chi2_quantile
from ugrt.robot.plan import read_plan, write_plan
from ugrt.robot.safety import SafetyGates

SEED = 4
# Measured on this session (seed 4): every target 0.028-0.034 mm from the truth, the tumour 0.082 mm,
# the demo's repeat MAE 0.097 mm (seeds 5, 6: targets up to 0.12 mm, tumour 0.11 mm). The bars
# leave room for other platforms, not for a pipeline that got worse by a factor of a few.
TARGET_MM, TUMOUR_MM, DEMO_MAE_MM = 0.3, 0.5, 0.3
CHI2_3_999 = chi2_quantile(0.999, 3)   # 16.27: a point's Mahalanobis^2 under its own covariance


@dataclass
class World:
    phantom: PhantomResult
    truth: Truth
    session_dir: Path        # a copy of the session folder alone, no truth/ beside it
    session: Session
    calibration: Calibration
    calibration_path: Path
    loc: Localization


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    ph = make_phantom(tmp_path_factory.mktemp("phantom") / "ph", PhantomConfig.small(seed=SEED))
    work = tmp_path_factory.mktemp("copy")
    sdir = work / "session"
    shutil.copytree(ph.session_dir, sdir)            # the session folder only
    session = read_session(sdir)
    run = calibrate_session(session, method="graph")
    cal_path = write_calibration(work / "calibration.json", run.calibration)
    loc = localize_session(session, run.calibration, LocalizeConfig())
    return World(ph, read_truth(ph.truth_dir), sdir, session, run.calibration, cal_path, loc)


def _ugrt(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run the real `ugrt` entry point in-process: exit code, stdout, stderr."""
    from ugrt.localize.cli import main
    monkeypatch.setattr(sys, "argv", ["ugrt", *args])
    import multiprocessing
    with pytest.raises(SystemExit) as e:
        main()
    out = capsys.readouterr()
    assert not multiprocessing.active_children()     # no helper process outlives the command
    return int(e.value.code or 0), out.out, out.err


def test_plan_from_a_session_copy_lands_on_the_truth(world: World, tmp_path):
    assert not (world.session_dir.parent / "truth").exists()
    assert world.session_dir.resolve() != world.phantom.session_dir.resolve()
    from ugrt.robot.planner import PlannerConfig
    loc = world.loc
    # Targets the arm cannot reach are marked, not fatal: reachability is the IK's business, tested there.
    plan = plan_localization(loc, LocalizeConfig().T_flange_probe, SafetyGates(allow_refused_targets=True),
                             PlannerConfig(on_failure="mark"))
    p = write_plan(tmp_path / "plan.json", plan)
    back = read_plan(p)
    true = {t.name: t.base_m for t in world.truth.targets}
    assert set(true) <= {t.name for t in back.targets}
    from ugrt.robot.transforms import apply_T
    for t in back.targets:   # extra targets (the skin above the tumour): their CT point where the truth puts the CT
        true.setdefault(t.name, apply_T(world.truth.T_base_ct, np.asarray(t.ct_m, float)[None])[0])
    planned = [t for t in back.targets if t.planned]
    assert planned, [t.message for t in back.targets]
    for t in planned:
        assert t.joints_rad is not None and t.approach_joints_rad is not None, t.name
    for t in back.targets:
        e = t.base_m - true[t.name]
        assert 1e3 * np.linalg.norm(e) < TARGET_MM, f"{t.name}: {1e3 * np.linalg.norm(e):.3f} mm from the truth"
        # its covariance holds the truth (d2 0.21-0.36 here; up to 5.5 on seeds 5, 6)
        assert e @ np.linalg.solve(t.cov_m2, e) < CHI2_3_999, t.name
    normals = {t.name: t.normal_base for t in world.truth.targets}
    for t in back.targets:
        if t.name not in normals:
            continue
        cos = float(t.normal_base @ normals[t.name])
        # worst 1.96 deg (R2-1, at the bottom of the concave region); the others under 1.3 deg
        assert cos > np.cos(np.radians(3.0)), f"{t.name}: probe axis off by {np.degrees(np.arccos(cos)):.1f} deg"
    e = back.tumor.base_m - world.truth.tumor_base_m
    assert 1e3 * np.linalg.norm(e) < TUMOUR_MM
    assert e @ np.linalg.solve(back.tumor.cov_m2, e) < CHI2_3_999      # 1.34
    # honest uncertainty: the covariances are real, positive definite, and neither absurdly large
    # nor absurdly small (sigmas 0.043-0.066 mm here; 0.034-0.058 mm on seeds 5, 6)
    for t in back.targets:
        w = np.linalg.eigvalsh(t.cov_m2)
        assert np.sqrt(w.min()) > 1e-5 and np.sqrt(w.max()) < 3e-4, t.name


def test_radius_gate_refuses_to_plan(world: World):
    from ugrt.robot.planner import PlannerConfig
    gates = SafetyGates(max_target_radius95_m=1e-5, allow_refused_targets=True)   # only the radius gate can fail
    with pytest.raises(SafetyError, match="95 % uncertainty radius .* > 0.01 mm"):
        plan_localization(world.loc, LocalizeConfig().T_flange_probe, gates, PlannerConfig(on_failure="mark"))


def test_failed_registration_refuses_to_plan(world: World):
    import copy
    loc = copy.copy(world.loc)
    loc.registration = copy.copy(world.loc.registration)
    loc.registration.converged = False
    loc.registration.failure = "fitness 0.31 < 0.85"
    with pytest.raises(SafetyError, match="registration failed.*fitness 0.31"):
        plan_localization(loc, LocalizeConfig().T_flange_probe, SafetyGates())


def _wrong_ct_session(world: World, dst: Path, scale: float = 1.3) -> Path:
    """The same session with another (30 % larger) patient's CT: the scan cannot match it."""
    import SimpleITK as sitk
    shutil.copytree(world.session_dir, dst)
    for name in ("ct.nii.gz", "labels.nii.gz"):
        f = dst / "ct" / name
        if f.exists():
            img = sitk.ReadImage(str(f))
            img.SetSpacing(tuple(s * scale for s in img.GetSpacing()))
            img.SetOrigin(tuple(o * scale for o in img.GetOrigin()))
            sitk.WriteImage(img, str(f))
    mk = dst / "ct" / "targets.mrk.json"
    if mk.exists():   # that patient's own markers, on that CT's skin (markers off the skin are refused early)
        from ugrt.datasets.markups import Markup, read_markups, write_mrk_json
        write_mrk_json(mk, [Markup(m.name, m.lps_m * scale, m.description) for m in read_markups(mk)])
    return dst


def test_cli_refuses_a_wrong_ct(world: World, tmp_path, monkeypatch, capsys):
    s = _wrong_ct_session(world, tmp_path / "session")
    out = tmp_path / "plan.json"
    code, _, err = _ugrt(monkeypatch, capsys, "localize", str(s), "--calibration", str(world.calibration_path),
                         "-o", str(out))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("error:"), err
    assert "registration" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_names_a_damaged_depth_image(world: World, tmp_path, monkeypatch, capsys):
    s = tmp_path / "session"
    shutil.copytree(world.session_dir, s)
    rel = world.session.views[-1].frames[-1].depth
    data = (s / rel).read_bytes()
    (s / rel).write_bytes(data[:len(data) // 3])     # cut short, as by a full disk
    out = tmp_path / "plan.json"
    code, _, err = _ugrt(monkeypatch, capsys, "localize", str(s), "--calibration", str(world.calibration_path),
                         "-o", str(out))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("error:"), err
    assert Path(rel).name in err and "Traceback" not in err
    assert not out.exists()


def test_cli_refuses_over_the_radius_gate(world: World, tmp_path, monkeypatch, capsys):
    out = tmp_path / "plan.json"
    code, _, err = _ugrt(monkeypatch, capsys, "localize", str(world.session_dir), "--calibration",
                         str(world.calibration_path), "-o", str(out), "--gate-mm", "0.001", "--no-ik")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("error:"), err
    assert "0.001 mm" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_marks_an_unreachable_target_and_plans_the_others(world: World, tmp_path, monkeypatch, capsys):
    # a marker on the patient's back, where the body lies on the couch: on the skin, out of the probe's reach
    from ugrt.datasets.markups import Markup, read_markups, write_mrk_json

    markers = read_markups(world.session_dir / "ct" / "targets.mrk.json")[:2]
    verts = world.loc.registration.ct_model.vertices_ct
    back = verts[np.argmax(verts[:, 1])]           # LPS +y: posterior
    write_mrk_json(tmp_path / "targets.mrk.json", markers + [Markup("BACK", back)])
    out = tmp_path / "plan.json"
    code, stdout, err = _ugrt(monkeypatch, capsys, "localize", str(world.session_dir), "--calibration",
                              str(world.calibration_path), "--targets", str(tmp_path / "targets.mrk.json"),
                              "-o", str(out))
    assert code == 0, err
    status = {t.name: t.status for t in read_plan(out).targets}
    assert status["BACK"] == "refused"
    assert [status[m.name] for m in markers] == ["planned", "planned"]
    # the refusal said once, in plan.json and on the console, with how `ugrt move` takes such a plan
    warnings = [w for w in read_plan(out).warnings if "BACK" in w]
    assert len(warnings) == 1 and warnings[0].startswith("target BACK refused")
    said = " ".join(stdout.split())
    assert said.count("target BACK refused") == 1 and "--skip-refused" in said


def test_the_plan_scene_keeps_the_couch_the_registration_cut(world: World, tmp_path, monkeypatch, capsys):
    """The couch is cut from the registration's cloud, not from the arm's way: the planning scene
    (and plan_scene.ply, which `ugrt move` measures against) holds the couch top the camera saw."""
    from ugrt.datasets.ply import read_ply
    from ugrt.registration.filters import ransac_plane

    reg = world.loc.registration
    couch, body = reg.couch_cloud_base, reg.body_cloud_base
    assert len(couch) > 1000
    # a flat top, facing up, under the body
    n, d, inliers = ransac_plane(couch, 0.004, 300, np.random.default_rng(0))
    n, d = (n, d) if n[2] > 0 else (-n, -d)
    assert len(inliers) > 0.9 * len(couch) and n[2] > np.cos(np.radians(5.0))
    assert (body @ n + d).min() > 0.0
    # with the room's fixed obstacles (`--room`: here a cabinet 1.2 m behind the arm, out of its
    # reach) beside them, recorded in plan.json
    from ugrt.datasets.io import ply_bytes
    from ugrt.robot.plan import read_plan
    cabinet = np.array([-1.2, 0.4, 0.2]) + np.random.default_rng(0).uniform(-0.2, 0.2, (500, 3))
    (tmp_path / "room.ply").write_bytes(ply_bytes(cabinet))
    out = tmp_path / "plan.json"
    code, _, err = _ugrt(monkeypatch, capsys, "localize", str(world.session_dir), "--calibration",
                         str(world.calibration_path), "--room", str(tmp_path / "room.ply"), "-o", str(out))
    assert code == 0, err
    scene = read_ply(tmp_path / "plan_scene.ply").vertices
    assert len(scene) == len(body) + len(couch) + len(cabinet) and np.sum(np.abs(scene @ n + d) < 0.004) >= len(inliers)
    assert np.allclose(scene[-len(cabinet):], cabinet, atol=1e-6)
    plan = read_plan(out)
    assert plan.extra["room"]["n_points"] == len(cabinet)
    # out of the arm's reach, it changes no target's plan, and the plan says it guards nothing
    assert any("room.ply lies within the arm's reach" in w and "guards nothing" in w for w in plan.warnings)
    from ugrt.robot.planner import PlannerConfig
    from ugrt.robot.room import Room
    tool, gates, cfg = LocalizeConfig().T_flange_probe, SafetyGates(allow_refused_targets=True), PlannerConfig(on_failure="mark")
    alone = plan_localization(world.loc, tool, gates, cfg)
    assert [(t.name, t.status, t.message) for t in plan.targets] == [(t.name, t.status, t.message) for t in alone.targets]
    # a room obstacle in one planned target's approach column (a 2 cm cube 80 mm above it along its
    # normal, where the probe stands at the approach) refuses that target
    t = next(t for t in alone.targets if t.planned)
    cube = t.base_m + 0.08 * t.normal_base + np.random.default_rng(1).uniform(-0.01, 0.01, (300, 3))
    blocked = plan_localization(world.loc, tool, gates, cfg, room=Room(cube, "cube.ply", "0" * 64))
    status = {b.name: b.status for b in blocked.targets}
    assert status[t.name] == "refused"
    assert not any("guards nothing" in w for w in blocked.warnings)
    # over every target (a couch drawn through the body, a room in another frame): refused whole,
    # each target's reason and the room named
    cubes = np.vstack([a.base_m + 0.08 * a.normal_base + np.random.default_rng(2).uniform(-0.01, 0.01, (100, 3))
                       for a in alone.targets])
    from ugrt.robot.errors import SafetyError
    with pytest.raises(SafetyError, match=r"no target could be planned: .*body or couch.*room's obstacles from cubes\.ply"):
        plan_localization(world.loc, tool, gates, cfg, room=Room(cubes, "cubes.ply", "0" * 64))


def test_cli_refuses_a_bad_room_before_any_work(world: World, tmp_path, monkeypatch, capsys):
    from ugrt.datasets.io import ply_bytes
    args = ("localize", str(world.session_dir), "--calibration", str(world.calibration_path), "-o", str(tmp_path / "p.json"))
    code, _, err = _ugrt(monkeypatch, capsys, *args, "--room", str(tmp_path / "none.ply"))
    assert code == 2 and "none.ply" in err and "room file not found" in err and "Traceback" not in err
    (tmp_path / "mm.ply").write_bytes(ply_bytes(np.random.default_rng(0).uniform(0, 1500.0, (50, 3))))
    code, _, err = _ugrt(monkeypatch, capsys, *args, "--room", str(tmp_path / "mm.ply"))
    assert code == 2 and "mm.ply" in err and "millimetres" in err
    code, _, err = _ugrt(monkeypatch, capsys, *args, "--room", str(tmp_path / "mm.ply"), "--no-ik")
    assert code == 2 and "--no-ik" in err
    assert not (tmp_path / "p.json").exists()


def test_cli_concave_marker_takes_a_slim_probe_not_a_wide_one(world: World, tmp_path, monkeypatch, capsys):
    # R2-1 lies at the bottom of the concave region (14 mm deep, ~70 mm across): a flat 100 mm
    # face meets the skin beside it at every turn; a slim probe fits (the collision file the user passes)
    from importlib import resources

    from ugrt.datasets.markups import read_markups, write_mrk_json

    marker = [m for m in read_markups(world.session_dir / "ct" / "targets.mrk.json") if m.name == "R2-1"]
    assert marker
    write_mrk_json(tmp_path / "targets.mrk.json", marker)
    text = resources.files("ugrt.robot").joinpath("collision_rm65.yaml").read_text()
    arm = text[:text.index("transit_capsules:")] + "transit_capsules:\n"
    heads = {"slim": "  - {name: h, kind: tool, frame: probe, a: [0, 0, -0.07], b: [0, 0, -0.008], radius: 0.008}\n",
             "wide": "  - {name: h, kind: tool, frame: probe, a: [-0.04, 0, -0.01], b: [0.04, 0, -0.01], radius: 0.01}\n"}
    got = {}
    for name, head in heads.items():
        (tmp_path / f"{name}.yaml").write_text(arm + head)
        out = tmp_path / f"{name}.json"
        code, _, err = _ugrt(monkeypatch, capsys, "localize", str(world.session_dir), "--calibration",
                             str(world.calibration_path), "--targets", str(tmp_path / "targets.mrk.json"),
                             "--collision", str(tmp_path / f"{name}.yaml"), "-o", str(out))
        assert code == 0, err
        got[name] = next(t for t in read_plan(out).targets if t.name == "R2-1")
    assert got["wide"].status == "refused" and "no turn of the probe" in got["wide"].message
    assert got["slim"].planned, got["slim"].message


def test_demo_end_to_end(world: World, tmp_path, monkeypatch):
    from ugrt.localize import demo as demo_mod
    from ugrt.localize.evaluate import EvalConfig

    def reuse_phantom(out_dir, config=None, progress=None):   # the fixture's world, not a second rendering
        shutil.copytree(world.phantom.session_dir, Path(out_dir) / "session")
        shutil.copytree(world.phantom.truth_dir, Path(out_dir) / "truth")
        return PhantomResult(Path(out_dir) / "session", Path(out_dir) / "truth", read_truth(Path(out_dir) / "truth"))

    monkeypatch.setattr(demo_mod, "make_phantom", reuse_phantom)
    said: list[str] = []
    res = demo_mod.run_demo(tmp_path / "demo", seed=SEED, stage=lambda s: None, say=said.append,
                            phantom=PhantomConfig.small(seed=SEED), eval_config=EvalConfig(n_repeat=1, seed=SEED))
    for name in ("calibration.json", "registration.json", "plan.json", "evaluation.json", "report.md"):
        assert (tmp_path / "demo" / name).is_file(), name
    plan = read_plan(tmp_path / "demo" / "plan.json")
    planned = [t for t in plan.targets if t.joints_rad is not None]
    assert planned and res.motions >= len(planned), f"{res.motions} motions for {len(planned)} targets"
    assert any("motions executed" in s for s in said)
    assert res.evaluation.repeat and "overall" in res.evaluation.repeat
    assert res.evaluation.repeat["overall"].mae_t_mm < DEMO_MAE_MM
    from ugrt.localize.visualize import rerun_available
    assert (tmp_path / "demo" / "run.rrd").is_file() == rerun_available()


def test_the_depth_correction_is_an_unknown_of_the_joint_solve(world: World):
    # The calibration says how its depth fit follows the hand-eye; the joint graph then solves the
    # depth with the scan, and its error is in T_base_ct's covariance once (no depth term on top).
    reg = world.loc.registration
    assert world.calibration.depth_fit.sensitivity_hand_eye is not None
    assert reg.joint is not None and reg.joint.depth_in_graph
    s, o = reg.joint.depth_scale_offset
    sig = world.calibration.depth_fit
    assert abs(s - world.calibration.depth_scale) < 5 * sig.sigma_scale
    assert abs(o - world.calibration.depth_offset_m) < 5 * sig.sigma_offset_m
    assert np.array_equal(world.loc.cov_T_base_ct, reg.cov_T_base_ct)


@pytest.fixture(scope="module")
def edited(world: World, tmp_path_factory) -> Localization:
    """The world's session with what other tools write that ugrt's own capture does not, same
    images: the D435i's colour-depth extrinsics (~15 mm apart) beside aligned depth, as the
    RealSense SDK reports them, and a last view marked partial (a capture interrupted mid-burst)."""
    import dataclasses
    import json

    from ugrt.robot.transforms import make_T, rot_z
    T_color_depth = make_T(rot_z(np.radians(0.3)), [0.015, 0.0001, 0.0003])
    sdir = tmp_path_factory.mktemp("edited") / "session"
    shutil.copytree(world.session_dir, sdir)
    path = sdir / "camera" / "intrinsics.json"
    doc = json.loads(path.read_text())
    assert doc["aligned"] is True and np.allclose(doc["T_color_depth"], np.eye(4))
    doc["T_color_depth"] = T_color_depth.tolist()
    path.write_text(json.dumps(doc))
    views = sdir / "scan" / "views.jsonl"
    rows = [json.loads(ln) for ln in views.read_text().splitlines()]
    rows[-1]["partial"] = True
    views.write_text("".join(json.dumps(r) + "\n" for r in rows))
    intr = dataclasses.replace(world.calibration.intrinsics, T_color_depth=T_color_depth)
    return localize_session(read_session(sdir), dataclasses.replace(world.calibration, intrinsics=intr),
                            LocalizeConfig())


def test_aligned_depth_is_in_the_colour_frame_whatever_t_color_depth_says(world: World, edited: Localization):
    # Aligned depth is on the colour grid, so its points are in the colour camera's frame, the
    # frame the hand-eye is of: the targets land where they do with the identity. Moving the
    # points by the extrinsics put them ~14 mm off.
    same = {t.name: t.base_m for t in world.loc.targets}
    assert [t.name for t in edited.targets] == list(same)
    for t in edited.targets:
        assert 1e3 * np.linalg.norm(t.base_m - same[t.name]) < 0.01, t.name
    assert edited.registration.fitness == pytest.approx(world.loc.registration.fitness, abs=1e-3)


def test_a_view_cut_short_by_an_interrupted_capture_is_named(world: World, edited: Localization):
    last = world.session.views[-1].id
    said = [w for w in edited.warnings if "cut short" in w]
    assert len(said) == 1 and f"[{last}]" in said[0] and "ugrt scan capture" in said[0], edited.warnings
    assert not any("cut short" in w for w in world.loc.warnings)


def test_cli_plans_only_for_the_sessions_own_arm(world: World, tmp_path, monkeypatch, capsys):
    # An arm ugrt has no kinematics of: the IK would plan it as an RM65-6F, so localising with the
    # IK is refused before any work; without it the plan names the session's arm, and `ugrt plan`
    # then refuses it as well.
    import json

    import ugrt.localize.pipeline as pipeline

    sdir = tmp_path / "session"
    shutil.copytree(world.session_dir, sdir)
    info = json.loads((sdir / "session.json").read_text())
    assert info["robot"] == "RM65-6F"
    info["robot"] = "UR5e"
    (sdir / "session.json").write_text(json.dumps(info))
    out = tmp_path / "plan.json"
    args = ["localize", str(sdir), "--calibration", str(world.calibration_path), "-o", str(out)]
    with monkeypatch.context() as m:
        m.setattr(pipeline, "localize_session", lambda *a, **k: pytest.fail("the run started before the refusal"))
        code, _, err = _ugrt(monkeypatch, capsys, *args)
    said = " ".join(err.split())
    assert code == 2 and str(sdir / "session.json") in said and "'robot'" in said and "--no-ik" in said, err
    assert not out.exists()
    code, _, err = _ugrt(monkeypatch, capsys, *args, "--no-ik")
    assert code == 0, err
    assert read_plan(out).robot == "UR5e"
    code, _, err = _ugrt(monkeypatch, capsys, "plan", str(out), "--scene", str(world.phantom.truth_dir / "body_base.ply"))
    assert code == 2 and "UR5e" in err, err


def test_localises_from_a_planning_systems_dicom_ct_and_rt_structure_set(world: World, tmp_path):
    # The session's CT as a treatment planning system exports it: a DICOM CT series and an RT
    # structure set (the body as EXTERNAL, the tumour as GTV, the skin markers as MARKER points),
    # in place of the NIfTI, the label map and the 3D Slicer markups. Same anatomy, same answer.
    from pydicom.uid import generate_uid
    from dicom_ct import image_of, write_ct_series
    from test_rtstruct import outline, write_rtstruct

    from ugrt.datasets.labels import BODY_NAMES, TUMOUR_NAMES, find_label
    from ugrt.datasets.markups import read_markups
    from ugrt.registration.ct_io import read_labels, read_volume

    sdir = tmp_path / "session"
    shutil.copytree(world.session_dir, sdir)
    ct_dir = sdir / "ct"
    ct = read_volume(ct_dir / "ct.nii.gz")
    lab = read_labels(ct_dir / "labels.nii.gz", world.session.ct.labels_names, reference=ct)
    marks = read_markups(ct_dir / "targets.mrk.json")
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    write_ct_series(ct_dir / "dicom", image_of(ct.array, ct.spacing_m, ct.origin_m, ct.direction), study, series, frame)
    T_mm = np.diag([1000.0, 1000.0, 1000.0, 1.0]) @ ct.index_to_ct
    body, tumour = lab.array == find_label(lab.names, *BODY_NAMES), lab.array == find_label(lab.names, *TUMOUR_NAMES)
    rois = [("Skin", "EXTERNAL", outline(body | tumour, T_mm)), ("GTV_1", "GTV", outline(tumour, T_mm))]
    rois += [(m.name, "MARKER", [("POINT", 1000.0 * m.lps_m[None])]) for m in marks]
    write_rtstruct(ct_dir / "RS.plan.dcm", rois, frame, study_uid=study, ct_series_uid=series)
    for f in ("ct.nii.gz", "labels.nii.gz", "labels.json", "targets.mrk.json"):
        (ct_dir / f).unlink()

    s = read_session(sdir)
    assert s.ct.volume == ct_dir / "dicom" and s.ct.labels == s.ct.targets == ct_dir / "RS.plan.dcm"
    loc = localize_session(s, world.calibration, LocalizeConfig())
    before = {t.name: t.base_m for t in world.loc.targets}
    assert [t.name for t in loc.targets] == list(before)
    for t in loc.targets:   # HU rounded to whole numbers for DICOM: 0.06 um here
        assert 1e3 * np.linalg.norm(t.base_m - before[t.name]) < 1e-3, t.name
    # the GTV filled from its contours is the label map's tumour, voxel for voxel
    assert 1e3 * np.linalg.norm(loc.tumor.base_m - world.loc.tumor.base_m) < 1e-6
    assert 1e3 * np.linalg.norm(loc.tumor.base_m - world.truth.tumor_base_m) < TUMOUR_MM
