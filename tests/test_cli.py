"""The headless command end to end, including bad input (clear message, exit code 2, no traceback)."""
import subprocess
import sys

from conftest import ROOT


def cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "addon.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_check_and_score_the_sample(sample_path):
    out = cli("check", sample_path, "--deep")
    assert out.returncode == 0, out.stderr
    assert "3 cameras" in out.stdout and "player 1: in 180 camera-frames" in out.stdout
    out = cli("score", sample_path / "gt.json", sample_path.parent / "reference_results" / "s02_walk_3cam.naive.json")
    assert out.returncode == 0 and "root-relative 96.1 mm" in out.stdout


def test_malformed_capture_gives_a_clear_error(tmp_path):
    (tmp_path / "capture.json").write_text('{"format": "spacetime-capture/1", "fps": 25, "frame_start": 1, "frame_end": 0, "cameras": []}')
    out = cli("check", tmp_path)
    assert out.returncode == 2
    assert "frame range 1..0 is empty" in out.stderr and "Traceback" not in out.stderr


def test_calibration_conversion(tmp_path, sample_path):
    out = cli("calibration", sample_path / "capture.json", tmp_path / "cal.toml")
    assert out.returncode == 0, out.stderr
    out = cli("calibration", tmp_path / "cal.toml", tmp_path / "cal.xml")
    assert out.returncode == 0 and (tmp_path / "cal.xml").is_file()


def test_runs_as_a_plain_script_like_blender_python_does(sample_path, tmp_path):
    # `blender -b --python addon/cli.py -- check CAPTURE` runs the file as a script, not as a package
    out = subprocess.run([sys.executable, str(ROOT / "addon" / "cli.py"), "--", "check", str(sample_path)],
                         capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "OK" in out.stdout


def test_estimate_writes_a_blend_and_export_writes_bvh(walks_db, tmp_path):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    capture = generate_capture(CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh")], n_frames=8, n_cameras=2,
                                           seed=9, footage=None), tmp_path / "cap")
    out = cli("estimate", capture, "--out", tmp_path / "r.json", "--database", walks_db.path, "--blend",
              tmp_path / "fit.blend", "--iterations", "2")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "fit.blend").stat().st_size > 10000
    out = cli("export", tmp_path / "r.json", "--format", "bvh", "--out", tmp_path / "bvh")
    assert out.returncode == 0, out.stderr
    from addon.core.database.bvh import parse_bvh

    bvh = parse_bvh(tmp_path / "bvh" / "player_1.bvh")
    assert bvh.n_frames == 8 and abs(bvh.fps - 25.0) < 1e-3


def test_players_fit_in_parallel_processes_with_the_same_result(walks_db, tmp_path):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture
    from addon.core.results.joints import read_joints
    import numpy as np

    players = [PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh"),
               PlayerSpec(2, "data/mocap/cmu_mb/09_01.bvh", start_xy=(-10.0, -19.0), heading_deg=160.0)]
    capture = generate_capture(CaptureSpec(players, n_frames=8, n_cameras=2, seed=3, footage=None), tmp_path / "cap")
    runs = {}
    for jobs in (1, 2):
        out = cli("estimate", capture, "--out", tmp_path / f"r{jobs}.json", "--database", walks_db.path,
                  "--iterations", "2", "--jobs", jobs)
        assert out.returncode == 0, out.stderr
        runs[jobs] = read_joints(tmp_path / f"r{jobs}.json")
    assert set(runs[2].players) == {"1", "2"}
    for pid in ("1", "2"):
        assert np.array_equal(runs[1].players[pid].positions, runs[2].players[pid].positions)


def test_calibration_into_a_capture_replaces_its_cameras_and_keeps_the_old_file(tmp_path, sample_copy):
    import json

    cal = tmp_path / "cal.toml"
    assert cli("calibration", sample_copy / "capture.json", cal).returncode == 0
    text = cal.read_text()
    cal.write_text(text.replace("3730.761764, 0.0", "3700.0, 0.0", 1))  # a recalibrated focal length
    before = (sample_copy / "capture.json").read_text()
    out = cli("calibration", cal, sample_copy / "capture.json")
    assert out.returncode == 0, out.stderr
    data = json.loads((sample_copy / "capture.json").read_text())
    assert data["cameras"][0]["K"][0][0] == 3700.0 and data["frame_end"] == 60
    assert (sample_copy / "capture.before-calibration-1.json").read_text() == before
    cal.write_text(text.replace('name = "cam_left"', 'name = "cam_west"'))  # no masks/cam_west: refused
    out = cli("calibration", cal, sample_copy / "capture.json")
    assert out.returncode == 2 and "cam_west" in out.stderr
    assert json.loads((sample_copy / "capture.json").read_text()) == data
    out = cli("calibration", cal, tmp_path / "nowhere" / "capture.json")
    assert out.returncode == 2 and "does not exist" in out.stderr


def test_every_argument_has_help_and_the_top_level_help_lists_examples_and_exit_codes():
    from addon.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    missing = [f"{name} {action.dest}" for name, p in sub.choices.items() for action in p._actions
               if not action.help and action.dest != "help"]
    assert not missing, missing
    text = parser.format_help()
    assert "examples:" in text and "130" in text and "exit codes" in text
    out = cli("estimate", "--help")
    assert "default:" in out.stdout and "default.stpdb" in out.stdout  # where the default database really is
