"""Conformance with DESIGN.md's output files and command line: the review's findings 1-7.

The session-scoped phantom `world` (a session copy without truth/, its calibration and one
localisation) is test_localize_pipeline's.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from cli_runner import run_ugrt
from test_localize_pipeline import _ugrt as _ugrt_checked, world  # noqa: F401  (world: a fixture)
from torso_plan import BODY, two_marker_plan, write_torso_ply

from ugrt.datasets.io import FormatError
from ugrt.datasets.markups import read_markups, write_mrk_json
from ugrt.datasets.session import read_session
from ugrt.datasets.truth import Truth, TruthTarget, read_truth, write_truth
from ugrt.robot.plan import PlanTarget, read_plan, write_plan
from ugrt.robot.transforms import make_T, rot_x, rot_z

BODY_CT = "tangent [rot, trans] of T_base_ct, body (ct) frame"   # registration.json's wording


def _error_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, text
    return lines[0]


# ---- 1: `ct extract` fills the entry the session's localisation looks up -------------------

def test_ct_extract_then_localize_extracts_once(world, tmp_path, monkeypatch, capsys):
    """The README tour: `ugrt ct extract` at planning time, `ugrt localize` later, one extraction."""
    from ugrt.registration import ct_cache
    from ugrt.registration.pipeline import RegistrationConfig

    cache = tmp_path / "cache"
    monkeypatch.setenv(ct_cache.ENV_DIR, str(cache))
    ct = world.session_dir / "ct"
    code, out, err = run_ugrt(monkeypatch, capsys, "ct", "extract", ct / "ct.nii.gz", "--labels", ct / "labels.nii.gz",
                              "-o", tmp_path / "ct_model")
    assert code == 0, err
    s = read_session(world.session_dir)
    key = ct_cache.ct_cache_key(s.ct.volume, s.ct.labels, s.ct.labels_names, s.ct.targets, RegistrationConfig().ct)
    assert [p.name for p in cache.glob("*.npz")] == [f"{key}.npz"]
    assert "targets.mrk.json" in " ".join(out.split())   # it says which targets it took
    model = json.loads((tmp_path / "ct_model" / "ct_model.json").read_text())
    names = json.dumps(model)
    assert all(m.name in names for m in read_markups(ct / "targets.mrk.json"))

    def extract_again(*args, **kwargs):
        raise AssertionError("the CT was extracted again")

    monkeypatch.setattr(ct_cache, "extract_ct_model", extract_again)
    code, _, err = _ugrt_checked(monkeypatch, capsys, "localize", str(world.session_dir), "--calibration",
                                 str(world.calibration_path), "-o", str(tmp_path / "plan.json"))
    assert code == 0, err
    assert [p.name for p in cache.glob("*.npz")] == [f"{key}.npz"]
    # one CT normal per target: ct_model.json's is the one the plan's probe axis was planned along
    plan = json.loads((tmp_path / "plan.json").read_text())
    R = np.asarray(plan["T_base_ct"])[:3, :3]
    n_ct = {t["name"]: np.asarray(t["normal_ct"]) for t in model["targets"]}
    planned = {t["name"]: np.asarray(t["normal_base"]) for t in plan["targets"] if t["name"] in n_ct}
    assert len(planned) == len(n_ct) > 0
    for name, n in planned.items():   # equal to rounding (a nearest-vertex normal is 0.1-5 deg off)
        np.testing.assert_allclose(n, R @ n_ct[name], atol=1e-9, err_msg=name)


def test_explicit_targets_win_over_the_ones_beside_the_ct(world, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("UGRT_CACHE_DIR", str(tmp_path / "cache"))
    ct = world.session_dir / "ct"
    mine = tmp_path / "mine.mrk.json"
    write_mrk_json(mine, read_markups(ct / "targets.mrk.json")[:1])
    code, out, err = run_ugrt(monkeypatch, capsys, "ct", "extract", ct / "ct.nii.gz", "--labels", ct / "labels.nii.gz",
                              "--targets", mine, "-o", tmp_path / "ct_model")
    assert code == 0, err
    assert "beside the CT" not in out


# ---- 2: every pose covariance says its frame --------------------------------------------------

def _pose_pair_calibration(mount: str, seed: int):
    from test_calib import _world

    from ugrt.calib.pipeline import calibrate_pose_pairs
    from ugrt.calib.poses_io import PosePair

    _, X, _, obs = _world(mount, 12, seed, 0.3)
    pairs = [PosePair(o.station_id, o.T_base_flange, o.T_cam_board) for o in obs]
    return X, calibrate_pose_pairs(pairs, "graph", mount).calibration


@pytest.mark.parametrize("mount, pose", [("eye-in-hand", "T_flange_cam"), ("eye-to-hand", "T_base_cam")])
def test_calibration_json_says_the_frame_of_its_covariance(tmp_path, mount, pose):
    from ugrt.calib.result import read_calibration, write_calibration

    _, cal = _pose_pair_calibration(mount, 2)
    path = write_calibration(tmp_path / "calibration.json", cal)
    d = json.loads(path.read_text())
    assert d[f"cov_{pose}"] is not None
    assert d["cov_frame"] == f"tangent [rot, trans] of {pose}, body (cam) frame"
    assert "cov_frame" not in read_calibration(path).extra          # a known field, not an extra one
    del d["cov_frame"]                                               # an older file
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert np.allclose(getattr(read_calibration(tmp_path / "old.json"), f"cov_{pose}"), d[f"cov_{pose}"])
    d["cov_frame"] = f"tangent [rot, trans] of {pose}, space (base) frame"
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"other.json: field 'cov_frame': expected .*body \(cam\)"):
        read_calibration(tmp_path / "other.json")


def test_the_calibration_covariance_is_in_the_body_frame():
    """The claim checked: the truth's error as a right perturbation (body frame) fits the
    covariance; as a left one (space frame) it does not. Eye-to-hand: T_base_cam's long lever arm
    (~0.9 m) tells the two apart."""
    import gtsam

    body, space = [], []
    for seed in range(300, 312):
        X, cal = _pose_pair_calibration("eye-to-hand", seed)
        T, C = gtsam.Pose3(cal.T_base_cam), cal.cov_T_base_cam
        xb = gtsam.Pose3.Logmap(gtsam.Pose3(X).between(T))                 # T = X Exp(xb)
        xs = gtsam.Pose3.Logmap(T.compose(gtsam.Pose3(X).inverse()))     # T = Exp(xs) X
        body.append(xb @ np.linalg.solve(C, xb))
        space.append(xs @ np.linalg.solve(C, xs))
    assert np.median(body) < 22.5                       # chi2(6) at 99.9 %
    assert np.median(space) > 5 * np.median(body)


def test_plan_json_says_the_frame_of_cov_T_base_ct(tmp_path):
    from ugrt.registration.result import COV_FRAME as REGISTRATION_FRAME

    path = write_plan(tmp_path / "plan.json", two_marker_plan())
    d = json.loads(path.read_text())
    # the registration's marginal plus the depth term, which localize adds in the same tangent
    assert d["cov_frame"] == BODY_CT == REGISTRATION_FRAME
    assert "cov_frame" not in read_plan(path).extra
    del d["cov_frame"]                                   # an older plan
    (tmp_path / "old.json").write_text(json.dumps(d))
    read_plan(tmp_path / "old.json")
    d["cov_frame"] = "tangent [rot, trans] of T_base_ct, space (base) frame"
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"other.json: field 'cov_frame'"):
        read_plan(tmp_path / "other.json")


def test_registration_json_says_the_frame_of_both_covariances(tmp_path):
    from ugrt.registration.result import RegistrationRecord, read_registration, write_registration

    rec = RegistrationRecord(np.eye(4), np.eye(6) * 1e-8, np.eye(4), 0.99, 3e-4, 0.8, True, {},
                             cov_T_flange_cam=np.eye(6) * 1e-9)
    path = write_registration(tmp_path / "registration.json", rec)
    d = json.loads(path.read_text())
    assert d["cov_frame"] == BODY_CT
    # the refined hand-eye's, as calibration.json words it for T_flange_cam
    assert d["cov_T_flange_cam_frame"] == "tangent [rot, trans] of T_flange_cam, body (cam) frame"
    assert "cov_T_flange_cam_frame" not in read_registration(path).extra
    d["cov_T_flange_cam_frame"] = "tangent [rot, trans] of T_flange_cam, space (flange) frame"
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"other.json: field 'cov_T_flange_cam_frame'"):
        read_registration(tmp_path / "other.json")
    no_cov = write_registration(tmp_path / "none.json", RegistrationRecord(np.eye(4), np.eye(6) * 1e-8, np.eye(4),
                                                                          0.99, 3e-4, 0.8, True, {}))
    assert "cov_T_flange_cam_frame" not in json.loads(no_cov.read_text())   # no covariance, no frame


def test_a_failed_registration_is_written_whole_and_read_back(tmp_path):
    from ugrt.registration.result import RegistrationRecord, read_registration, write_registration

    failed = RegistrationRecord(np.eye(4), np.full((6, 6), np.nan), np.eye(4), 0.31, float("nan"), 0.2, False, {},
                                cov_T_flange_cam=np.full((6, 6), np.nan), failure="fitness 0.31 < 0.5")
    path = write_registration(tmp_path / "registration.json", failed)
    d = json.loads(path.read_text())
    assert d["cov_T_base_ct"][0][0] is None and d["rmse_m"] is None   # strict JSON: null, not NaN
    back = read_registration(path)
    assert not back.converged and back.failure == "fitness 0.31 < 0.5" and back.fitness == 0.31
    assert np.isnan(back.rmse_m) and np.isnan(back.cov_T_base_ct).all() and np.isnan(back.cov_T_flange_cam).all()
    d["converged"] = True   # a converged one must have measured its covariance
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"bad.json: field 'cov_T_base_ct'"):
        read_registration(tmp_path / "bad.json")


def test_plan_json_says_the_frame_of_the_3x3_covariances(tmp_path):
    """tumor.cov_m2 and targets[].cov_m2 are position covariances along the base axes, and say so."""
    path = write_plan(tmp_path / "plan.json", two_marker_plan())
    d = json.loads(path.read_text())
    assert d["cov_m2_frame"] == "base"
    assert "cov_m2_frame" not in read_plan(path).extra   # a known field: written once, not kept as an extra
    del d["cov_m2_frame"]                                # an older plan
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert np.allclose(read_plan(tmp_path / "old.json").tumor.cov_m2, d["tumor"]["cov_m2"])
    d["cov_m2_frame"] = "ct"
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"other.json: field 'cov_m2_frame': expected 'base'"):
        read_plan(tmp_path / "other.json")


def test_evaluation_json_says_the_axes_of_its_errors():
    from ugrt.localize.evaluate import Evaluation
    from ugrt.localize.metrics import error_stats

    p = np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.301]])
    s = error_stats(p, p + 0.001, np.tile(np.eye(3) * 1e-6, (2, 1, 1)))
    d = json.loads(json.dumps(Evaluation({"overall": s}, s, s).to_json()))
    assert d["axes"] == "base" and d["cov_m2_frame"] == "base"
    assert d["repeat_positioning"]["overall"]["mae_x_mm"] == pytest.approx(1.0)   # the fields it speaks for


# ---- 3: `ugrt plan` marks a refused target, as `ugrt localize` does; `ugrt move` gates it ---------

def _plan_with_targets_off_the_skin(tmp_path, keep_reachable: bool = True):
    plan = two_marker_plan()
    if not keep_reachable:
        plan.targets = []
    p, n = BODY.surface(0.25, 0.0)
    for name, off in (("R3-1", 0.02), ("R3-2", 0.03)):    # 20 and 30 mm above the skin: no contact there
        plan.targets.append(PlanTarget(name, p + off * n, np.eye(3) * (0.3e-3) ** 2, n, region=3))
    write_torso_ply(tmp_path / "scene.ply")
    return write_plan(tmp_path / "plan.json", plan)


def test_plan_marks_a_refused_target_and_move_takes_it_only_skipping_it(tmp_path, monkeypatch, capsys):
    src = _plan_with_targets_off_the_skin(tmp_path)
    out = tmp_path / "planned.json"
    code, stdout, err = run_ugrt(monkeypatch, capsys, "plan", src, "--scene", tmp_path / "scene.ply", "-o", out)
    assert code == 0, err
    plan = read_plan(out)
    assert {t.name: t.status for t in plan.targets} == {"R1-1": "planned", "R2-1": "planned",
                                                         "R3-1": "refused", "R3-2": "refused"}
    assert sum("R3-1" in w for w in plan.warnings) == 1
    said = " ".join(stdout.split())
    assert "warning: 2 targets refused (R3-1, R3-2)" in said and "--skip-refused" in said
    # the flag older scripts pass is still taken, to the same effect
    code, _, err = run_ugrt(monkeypatch, capsys, "plan", src, "--scene", tmp_path / "scene.ply", "--mark-refused",
                            "-o", tmp_path / "again.json")
    assert code == 0, err
    assert [t.status for t in read_plan(tmp_path / "again.json").targets] == [t.status for t in plan.targets]
    code, stdout, err = run_ugrt(monkeypatch, capsys, "move", out, "--robot", "realman://127.0.0.1:9")
    assert code == 2 and "targets not planned: R3-1" in err, err
    code, stdout, err = run_ugrt(monkeypatch, capsys, "move", out, "--robot", "realman://127.0.0.1:9", "--skip-refused")
    assert code == 0, err
    assert "dry run" in stdout and "R3-1" not in stdout and "R1-1" in stdout


def test_plan_with_no_reachable_target_writes_nothing(tmp_path, monkeypatch, capsys):
    """As `ugrt localize` refuses it: a plan no move could run must not replace one that could."""
    src = _plan_with_targets_off_the_skin(tmp_path, keep_reachable=False)
    before = src.read_bytes()
    code, _, err = run_ugrt(monkeypatch, capsys, "plan", src, "--scene", tmp_path / "scene.ply")
    assert code == 2 and "no target could be planned, nothing written" in err and "R3-2" in err, err
    assert src.read_bytes() == before


# ---- 4: a refusal is said once: tests/test_localize_pipeline.py, test_cli_marks_an_unreachable_target_...


# ---- 5: the help lists every method at 80 columns ---------------------------------------------

def test_calib_solve_help_shows_every_method_at_80_columns(monkeypatch, capsys):
    from ugrt.calib.pipeline import METHODS

    monkeypatch.setenv("COLUMNS", "80")
    monkeypatch.delenv("TERMINAL_WIDTH", raising=False)
    code, out, _ = run_ugrt(monkeypatch, capsys, "calib", "solve", "--help")
    assert code == 0
    lines = out.splitlines()
    i = next(k for k, ln in enumerate(lines) if "--method" in ln)
    j = next(k for k, ln in enumerate(lines) if "--mount" in ln)
    assert max(len(ln) for ln in lines) <= 80
    col = lines[i].index("<str>") + len("<str>")
    cell = " ".join(ln[col:].strip(" │") for ln in lines[i:j])
    assert "…" not in cell, cell
    assert set(METHODS + ("shah", "li", "all")) <= set(re.findall(r"[a-z]+", cell)), cell


# ---- 6: one clean message for an unreadable CT --------------------------------------------

def test_phantom_from_ct_and_ct_extract_say_the_same_clean_thing(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "some.json"
    bad.write_text("{}")
    code, _, err = run_ugrt(monkeypatch, capsys, "phantom", "make", tmp_path / "ph", "--from-ct", bad)
    assert code == 2
    phantom = _error_line(err)
    code, _, err = run_ugrt(monkeypatch, capsys, "ct", "extract", bad, "-o", tmp_path / "ct_model")
    assert code == 2
    assert phantom == _error_line(err)
    assert phantom.startswith(f"error: {bad}: SimpleITK cannot read it (")
    assert ".cxx" not in phantom and "Exception thrown" not in phantom
    assert not (tmp_path / "ph").exists() and not (tmp_path / "ct_model").exists()


# ---- 7: truth.json holds null where a pose has no meaning ---------------------------------------

def test_eye_to_hand_truth_writes_null_not_identity(tmp_path):
    from ugrt.datasets.phantom import PhantomConfig, make_phantom

    res = make_phantom(tmp_path, PhantomConfig.small(seed=3, n_stations=4, n_views=0, mount="eye-to-hand",
                                                     write_ct=False))
    d = json.loads((res.truth_dir / "truth.json").read_text())
    assert d["mount"] == "eye-to-hand" and d["T_flange_cam"] is None and d["T_base_board"] is None
    t = read_truth(res.truth_dir)
    assert t.mount == "eye-to-hand" and t.T_flange_cam is None and t.T_base_board is None
    assert np.asarray(t.extra["T_base_cam"]).shape == (4, 4) and np.asarray(t.extra["T_flange_board"]).shape == (4, 4)


def _truth(mount: str = "eye-in-hand", stations: int = 1) -> Truth:
    T = make_T(rot_x(0.3) @ rot_z(-0.2), [0.05, -0.02, 0.07])
    return Truth(T, T, np.eye(4), np.zeros(3), np.zeros(3),
                 [TruthTarget("R1-1", 1, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 1.0]))],
                 [np.eye(4)] * stations, [], mount=mount)


def _edit(folder, **fields):
    path = folder / "truth.json"
    d = json.loads(path.read_text())
    d.update(fields)
    path.write_text(json.dumps(d))


def test_truth_reader_takes_null_only_where_the_pose_does_not_apply(tmp_path):
    eye = np.eye(4).tolist()
    write_truth(tmp_path, _truth("eye-to-hand"))
    _edit(tmp_path, T_flange_cam=eye, T_base_board=eye)          # an older file's placeholders
    t = read_truth(tmp_path)
    assert t.T_flange_cam is None and t.T_base_board is None
    write_truth(tmp_path, _truth("eye-in-hand", stations=0))       # no stations: no board
    _edit(tmp_path, T_base_board=None)
    t = read_truth(tmp_path)
    assert t.T_base_board is None and t.T_flange_cam is not None
    write_truth(tmp_path, _truth("eye-in-hand"))
    _edit(tmp_path, T_flange_cam=None)
    with pytest.raises(FormatError, match=r"truth.json: field 'T_flange_cam': expected a 4x4 pose"):
        read_truth(tmp_path)
    write_truth(tmp_path, _truth("eye-in-hand"))
    _edit(tmp_path, T_base_board=None)
    with pytest.raises(FormatError, match=r"truth.json: field 'T_base_board'"):
        read_truth(tmp_path)
