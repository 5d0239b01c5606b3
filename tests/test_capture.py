"""Capture through the real SDKs: recordings played by pyrealsense2, the arm by the official
Realman SDK talking to our simulator on 127.0.0.1. Interruptions keep every finished frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pyrealsense2")
pytest.importorskip("Robotic_Arm.rm_robot_interface")

from ugrt.datasets.io import FormatError  # noqa: E402
from ugrt.datasets.session import (BoardSpec, CameraIntrinsics, ScanFrame, ScanView, SessionInfo, Station,  # noqa: E402
                                   StreamIntrinsics, now_iso, read_session, write_board, write_depth_png,
                                   write_intrinsics, write_png, write_session_info, write_stations, write_views)
from ugrt.localize.capture import CaptureConfig, CaptureError, capture_calibration, capture_scan  # noqa: E402
from ugrt.localize.realsense import RealSenseCamera  # noqa: E402
from ugrt.localize.recording import poses_path_for, session_to_recording  # noqa: E402
from ugrt.robot.kinematics import RM65_6F, fk  # noqa: E402
from ugrt.robot.errors import UgrtError  # noqa: E402
from ugrt.robot.realman import RealmanArm  # noqa: E402
from ugrt.robot.simulator import ArmSimulator  # noqa: E402
from ugrt.robot.transforms import pose_error  # noqa: E402

from cli_runner import run_ugrt   # tests/cli_runner.py

W, H = 424, 240   # small frames keep these tests quick; 848x480 runs in test_capture_phantom / test_realsense
UNITS = 0.0001
FAST = CaptureConfig(speed_frac=0.5, settle_time_s=0.1, poll_s=0.02)
Q0 = np.radians([0.0, 20.0, 70.0, 0.0, 80.0, 0.0])
PLAN = Q0 + np.radians([[0, 0, 0, 0, 0, 0], [6, 4, -5, 3, 2, 10], [-6, -3, 5, -3, 4, -10], [3, 6, -2, 5, -4, 5]])
FRAMES = 2


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A small session as a camera would leave it: smooth depth with dropouts, textured colour."""
    root = tmp_path_factory.mktemp("src") / "session"
    rng = np.random.default_rng(3)
    intr = StreamIntrinsics(W, H, 304.5, 304.2, 213.1, 120.6)
    write_session_info(root, SessionInfo(created=now_iso(), camera_serial="043322071234", depth_units_m=UNITS))
    write_intrinsics(root, CameraIntrinsics(intr, intr))
    write_board(root, BoardSpec())
    yy, xx = np.mgrid[0:H, 0:W]
    views, stations = [], []
    for v, q in enumerate(PLAN):
        frames = []
        for k in range(FRAMES):
            depth_m = 0.38 + 0.05 * np.cos((xx - 212) / 150.0) * np.cos((yy - 120) / 100.0) + 0.0004 * rng.standard_normal((H, W))
            depth_m[rng.random((H, W)) < 0.03] = 0.0
            c, d = f"scan/{v:03d}/color_{k:02d}.png", f"scan/{v:03d}/depth_{k:02d}.png"
            texture = (xx[..., None] * [0.6, 1.0, 1.4] + yy[..., None] * [1.2, 0.4, 0.8] + 17 * (2 * v + k)) % 256
            write_png(root / c, (texture + rng.integers(0, 8, (H, W, 3))).astype(np.uint8))
            write_depth_png(root / d, depth_m, UNITS)
            frames.append(ScanFrame(c, d, k / 30))
        views.append(ScanView(v, q, fk(RM65_6F, q), frames))
        stations.append(Station(v, q, fk(RM65_6F, q), frames[0].color, frames[0].depth))
    write_views(root, views)
    write_stations(root, stations)
    return read_session(root)


@pytest.fixture(scope="module")
def scan_recording(source, tmp_path_factory):
    return session_to_recording(source.root, tmp_path_factory.mktemp("rec") / "scan.db3", part="scan")[0]


@pytest.fixture(scope="module")
def calib_recording(source, tmp_path_factory):
    return session_to_recording(source.root, tmp_path_factory.mktemp("rec") / "calib.db3", part="calib")[0]


@pytest.fixture
def sim():
    with ArmSimulator(host="127.0.0.1", port=0, q0_rad=Q0, time_scale=0.1) as s:
        yield s


@pytest.fixture
def arm(sim):
    a = RealmanArm.connect(sim.uri, timeout_s=0.5)
    yield a
    a.close()


def _assert_view_matches_source(s, src, vid, n_frames=FRAMES):
    v = next(v for v in s.views if v.id == vid)
    assert len(v.frames) == n_frames
    for f, f_src in zip(v.frames, src.views[vid].frames):
        assert (s.root / f.color).is_file() and (s.root / f.depth).is_file()
        assert np.abs(s.load_depth_m(f.depth) - src.load_depth_m(f_src.depth)).max() <= UNITS
        assert np.array_equal(s.load_color(f.color), src.load_color(f_src.color))


def test_scan_capture_from_recording(source, scan_recording, arm, sim, tmp_path):
    with RealSenseCamera(recording=scan_recording) as cam:
        res = capture_scan(tmp_path / "s", arm, cam, PLAN, frames_per_view=FRAMES, config=FAST)
    assert res.captured == [0, 1, 2, 3] and not res.resumed and not res.warnings
    s = read_session(tmp_path / "s")   # validates every field and path
    assert s.info.depth_units_m == UNITS and s.info.camera_serial == "043322071234"
    assert np.allclose(s.intrinsics.color.K, source.intrinsics.color.K)
    for v in s.views:
        _assert_view_matches_source(s, source, v.id)
        assert np.max(np.abs(v.joints_rad - PLAN[v.id])) < np.radians(0.05)   # measured, at the command
        rot, pos = pose_error(v.T_base_flange, fk(RM65_6F, v.joints_rad))
        assert pos < 1e-9 and rot < 1e-9                                      # FK of the measured joints
    rows = [json.loads(line) for line in (tmp_path / "s/scan/views.jsonl").read_text().splitlines()]
    for r in rows:   # the controller's own pose is kept beside ours; they agree to wire resolution
        _, pos = pose_error(np.array(r["T_base_flange_controller"]), np.array(r["T_base_flange"]))
        assert pos < 1e-5
    assert sim.stops == 0


def test_calibration_capture_from_recording(source, calib_recording, arm, tmp_path):
    with RealSenseCamera(recording=calib_recording) as cam:
        res = capture_calibration(tmp_path / "c", arm, cam, PLAN, config=FAST)
    assert res.captured == [0, 1, 2, 3]
    s = read_session(tmp_path / "c")
    assert s.board == BoardSpec() and len(s.stations) == 4
    for st, st_src in zip(s.stations, source.stations):
        assert np.array_equal(s.load_color(st.color), source.load_color(st_src.color))
        assert np.abs(s.load_depth_m(st.depth) - source.load_depth_m(st_src.depth)).max() <= UNITS
        assert np.max(np.abs(st.joints_rad - PLAN[st.id])) < np.radians(0.05)


class InterruptingCamera(RealSenseCamera):
    """Ctrl-C arrives while the camera delivers frame `at` of the run."""

    def __init__(self, *a, at: int, **k):
        super().__init__(*a, **k)
        self.at = at

    def grab(self):
        if self.frames_read == self.at:
            raise KeyboardInterrupt
        return super().grab()


def test_interrupted_scan_keeps_every_finished_frame_and_resumes(source, scan_recording, arm, sim, tmp_path):
    out = tmp_path / "s"
    with pytest.raises(KeyboardInterrupt):
        with InterruptingCamera(recording=scan_recording, at=2 * FRAMES + 1) as cam:   # mid-burst of view 2
            capture_scan(out, arm, cam, PLAN, frames_per_view=FRAMES, config=FAST)
    assert sim.stops >= 1                               # the arm was told to stop
    s = read_session(out)
    assert [v.id for v in s.views] == [0, 1, 2]
    _assert_view_matches_source(s, source, 0)
    _assert_view_matches_source(s, source, 1)
    _assert_view_matches_source(s, source, 2, n_frames=1)   # the one frame taken before Ctrl-C
    # A re-run with the same plan retakes the cut view and goes on.
    with RealSenseCamera(recording=scan_recording) as cam:
        res = capture_scan(out, arm, cam, PLAN, frames_per_view=FRAMES, config=FAST)
    assert res.resumed == [0, 1] and res.captured == [2, 3]
    s = read_session(out)
    assert [v.id for v in s.views] == [0, 1, 2, 3] and all(len(v.frames) == FRAMES for v in s.views)
    assert "partial" not in (out / "scan/views.jsonl").read_text()


def test_arm_fault_keeps_finished_stations(source, calib_recording, arm, sim, tmp_path):
    out = tmp_path / "c"

    def after(i, n):
        if i == 1:   # the controller halts the next move short of its target (a protective stop)
            sim.faults.stop_after_s = 0.0

    with RealSenseCamera(recording=calib_recording) as cam:
        with pytest.raises(UgrtError) as e:
            capture_calibration(out, arm, cam, PLAN, config=FAST, progress=after)
    assert "stop" in str(e.value).lower()
    s = read_session(out)
    assert [st.id for st in s.stations] == [0, 1]
    for st in s.stations:
        assert (out / st.color).is_file() and (out / st.depth).is_file()
    sim.faults.stop_after_s = None
    with RealSenseCamera(recording=calib_recording) as cam:
        res = capture_calibration(out, arm, cam, PLAN, config=FAST)
    assert res.resumed == [0, 1] and res.captured == [2, 3]


def test_rerun_with_another_plan_is_refused(scan_recording, arm, tmp_path):
    out = tmp_path / "s"
    with RealSenseCamera(recording=scan_recording) as cam:
        capture_scan(out, arm, cam, PLAN[:1], frames_per_view=1, config=FAST)
    before = (out / "scan/views.jsonl").read_text()
    with RealSenseCamera(recording=scan_recording) as cam:
        with pytest.raises(CaptureError, match="different plan"):
            capture_scan(out, arm, cam, PLAN[1:], frames_per_view=1, config=FAST)
    assert (out / "scan/views.jsonl").read_text() == before


def test_plan_outside_joint_limits_is_refused_before_any_move(scan_recording, arm, sim, tmp_path):
    plan = PLAN.copy()
    plan[2, 1] = np.radians(140.0)   # joint 2 is limited to +-130 deg
    with RealSenseCamera(recording=scan_recording) as cam:
        with pytest.raises(CaptureError, match="view 2: .* outside the RM65-6F joint limits"):
            capture_scan(tmp_path / "s", arm, cam, plan, frames_per_view=1, config=FAST)
    assert not any(m.get("command") == "movej" for m in sim.log)
    assert not (tmp_path / "s").exists()


def test_line_cut_by_a_kill_is_dropped_on_resume(scan_recording, arm, tmp_path):
    out = tmp_path / "s"
    with RealSenseCamera(recording=scan_recording) as cam:
        capture_scan(out, arm, cam, PLAN[:1], frames_per_view=1, config=FAST)
    views = out / "scan/views.jsonl"
    complete = views.read_text()
    views.write_text(complete + complete[: len(complete) // 2])   # killed while appending view 1
    with pytest.raises(FormatError, match="not valid JSON"):
        read_session(out)
    with RealSenseCamera(recording=scan_recording) as cam:
        res = capture_scan(out, arm, cam, PLAN[:2], frames_per_view=1, config=FAST)
    assert res.resumed == [0] and res.captured == [1]
    assert [v.id for v in read_session(out).views] == [0, 1]


# ---- the command line -------------------------------------------------------------------

_ugrt = run_ugrt


def test_cli_scan_import(source, scan_recording, monkeypatch, capsys, tmp_path):
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "import", scan_recording, tmp_path / "imp")
    assert code == 0, err
    assert "imported 4 views, 8 frames" in out and "warning" not in out
    s = read_session(tmp_path / "imp")
    for v, v_src in zip(s.views, source.views):
        assert v.id == v_src.id and np.allclose(v.T_base_flange, v_src.T_base_flange)
        assert np.allclose(v.joints_rad, v_src.joints_rad)
        _assert_view_matches_source(s, source, v.id)
    # importing twice into the same session is refused, nothing changes
    before = (tmp_path / "imp/scan/views.jsonl").read_text()
    code, _, err = _ugrt(monkeypatch, capsys, "scan", "import", scan_recording, tmp_path / "imp")
    assert code == 2 and "already holds scan views" in err
    assert (tmp_path / "imp/scan/views.jsonl").read_text() == before
    # export the imported session again: the same frames and poses come back
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "export", tmp_path / "imp", tmp_path / "again.db3")
    assert code == 0, err
    assert poses_path_for(tmp_path / "again.db3").read_text() == poses_path_for(scan_recording).read_text()
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "import", tmp_path / "again.db3", tmp_path / "imp2")
    assert code == 0, err
    again = read_session(tmp_path / "imp2")
    for v in again.views:
        _assert_view_matches_source(again, source, v.id)
    # fewer frames a view than recorded: the rest are reported, not silently lost
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "import", scan_recording, tmp_path / "imp1",
                           "--frames-per-view", "1")
    assert code == 0 and "imported 4 views, 4 frames" in out and "more frames than the poses ask for" in out
    assert [len(v.frames) for v in read_session(tmp_path / "imp1").views] == [1, 1, 1, 1]


@pytest.mark.parametrize("kind", ["missing", "corrupt", "no-poses"])
def test_cli_scan_import_refuses_bad_recordings(kind, scan_recording, monkeypatch, capsys, tmp_path):
    rec = tmp_path / "r.db3"
    if kind == "corrupt":
        rec.write_bytes(scan_recording.read_bytes()[:3000])
        poses_path_for(rec).write_text(poses_path_for(scan_recording).read_text())
    elif kind == "no-poses":
        rec.write_bytes(scan_recording.read_bytes())
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "import", rec, tmp_path / "imp")
    assert code == 2
    named = poses_path_for(rec) if kind == "no-poses" else rec
    assert "Traceback" not in err and str(named) in err and err.count("\n") == 1
    assert {"missing": "recording not found", "corrupt": "cannot play", "no-poses": "pose file not found"}[kind] in err
    assert not (tmp_path / "imp" / "scan").exists()


def test_cli_scan_and_calib_capture(source, scan_recording, calib_recording, sim, monkeypatch, capsys, tmp_path):
    # The plan comes from the recordings' pose sidecars; the arm is the simulator via the SDK.
    from ugrt.robot.realman import RealmanAddress
    from ugrt.robot.watchdog import StopWatchdog
    watched, enter = [], StopWatchdog.__enter__    # capture moves the arm next to the patient: watched too
    monkeypatch.setattr(StopWatchdog, "__enter__", lambda self: (watched.append(self.address), enter(self))[1])
    code, out, err = _ugrt(monkeypatch, capsys, "scan", "capture", tmp_path / "s", "--robot", sim.uri,
                           "--recording", scan_recording, "--speed", "1.0")
    assert code == 0, err
    assert "captured 4" in out
    s = read_session(tmp_path / "s")
    assert len(s.views) == 4 and all(len(v.frames) == FRAMES for v in s.views)
    code, out, err = _ugrt(monkeypatch, capsys, "calib", "capture", tmp_path / "s", "--robot", sim.uri,
                           "--recording", calib_recording, "--speed", "1.0")
    assert code == 0, err
    s = read_session(tmp_path / "s")
    assert len(s.stations) == 4 and len(s.views) == 4
    assert watched == [RealmanAddress.parse(sim.uri)] * 2 and "watchdog" not in err
    # a recording too short for the plan: a clear error, and what was taken is kept
    code, _, err = _ugrt(monkeypatch, capsys, "scan", "capture", tmp_path / "short", "--robot", sim.uri,
                         "--recording", scan_recording, "--frames", "3", "--speed", "1.0")
    assert code == 2 and "recording ended after 8 frames" in err and "Traceback" not in err
    short = read_session(tmp_path / "short")
    assert [len(v.frames) for v in short.views] == [3, 3, 2]
    assert [v.partial for v in short.views] == [False, False, True]   # the session says which burst was cut short
    code, _, err = _ugrt(monkeypatch, capsys, "scan", "capture", tmp_path / "s2", "--robot", "realman://127.0.0.1:1",
                         "--recording", scan_recording)
    assert code == 2 and "could not connect" in err
    code, _, err = _ugrt(monkeypatch, capsys, "scan", "capture", tmp_path / "s3", "--robot", sim.uri,
                         "--camera", "000000000001", "--views", source.root / "scan/views.jsonl")
    assert code == 2 and "no RealSense camera connected" in err    # this machine has no camera
    assert not (tmp_path / "s3").exists()


def test_joint_plans_from_files(tmp_path):
    from ugrt.localize.capture import read_joint_plan

    # `ugrt calib plan` writes {"stations": [{"joints_rad": ...}, ...]}
    plan_json = tmp_path / "calib_plan.json"
    plan_json.write_text(json.dumps({"schema": "ugrt.calib_plan/1",
                                     "stations": [{"id": i, "joints_rad": q.tolist()} for i, q in enumerate(PLAN)]}))
    assert np.allclose(read_joint_plan(plan_json), PLAN)
    lines = tmp_path / "plan.jsonl"
    lines.write_text("".join(json.dumps({"joints_deg": np.degrees(q).tolist()}) + "\n" for q in PLAN))
    assert np.allclose(read_joint_plan(lines), PLAN)
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"joints_rad": [0.1] * 5}) + "\n")
    with pytest.raises(FormatError, match="expected 6 joint values"):
        read_joint_plan(bad)
    deg = tmp_path / "deg.json"
    deg.write_text(json.dumps([np.degrees(q).tolist() for q in PLAN]))   # degrees given as radians
    with pytest.raises(CaptureError, match="look like degrees"):
        read_joint_plan(deg)


def test_calibration_burst_at_each_station(source, tmp_path):
    """`--frames 2`: both colour frames of each station land in stations.jsonl as a list, in order."""
    src = tmp_path / "src"
    import shutil
    shutil.copytree(source.root, src)
    write_stations(src, [Station(v.id, v.joints_rad, v.T_base_flange, v.frames[0].color, v.frames[0].depth,
                                 (v.frames[1].color,)) for v in source.views])
    burst = read_session(src)
    rec = session_to_recording(src, tmp_path / "burst.db3", part="calib")[0]
    with ArmSimulator(host="127.0.0.1", port=0, q0_rad=Q0, time_scale=0.1) as sim, \
            RealmanArm.connect(sim.uri, timeout_s=0.5) as arm, RealSenseCamera(recording=rec) as cam:
        res = capture_calibration(tmp_path / "c", arm, cam, PLAN, config=FAST, frames_per_station=2)
    assert res.captured == [0, 1, 2, 3]
    s = read_session(tmp_path / "c")
    for st, st_src in zip(s.stations, burst.stations):
        assert len(st.colors) == 2
        for c, c_src in zip(st.colors, st_src.colors):
            assert np.array_equal(s.load_color(c), burst.load_color(c_src))
    with pytest.raises(CaptureError, match="at least 1"):
        capture_calibration(tmp_path / "d", None, None, PLAN, frames_per_station=0)
