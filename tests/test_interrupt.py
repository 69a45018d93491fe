"""Ctrl-C and kill -9 against the real commands: a quick exit 130, the previous output untouched, no stray files.

Each command runs as its own process on the sample capture (two players for --jobs: the sample's player and a
copy of it shifted in every camera), with a previous output in place that must survive byte for byte.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "addon.cli", *map(str, args)]


def _interrupt(cmd, wait_for: str | None = None, after: float = 4.0, sig=signal.SIGINT, timeout: float = 120):
    """Start ``cmd``, send ``sig`` to it alone once ``wait_for`` is printed (or ``after`` seconds), and return
    (exit status, seconds from the signal to the exit, stderr)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started = time.monotonic()
    if wait_for is not None:
        for line in proc.stdout:
            if wait_for in line:
                break
            assert time.monotonic() - started < timeout, f"{wait_for!r} never printed"
    else:
        time.sleep(after)
    assert proc.poll() is None, f"the command ended before the signal: {proc.communicate()}"
    sent = time.monotonic()
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=timeout)
    return proc.returncode, time.monotonic() - sent, err


def _listing(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


@pytest.fixture(scope="module")
def two_players(tmp_path_factory, sample_path):
    """The sample capture with a second player: player 1's silhouette shifted 200 px right, labelled 2."""
    import cv2

    from addon.core.capture.format import Capture, encode_label_png

    root = tmp_path_factory.mktemp("two-players") / "capture"
    shutil.copytree(sample_path, root, ignore=shutil.ignore_patterns("footage", "gt.json"))
    capture = Capture.open(root)
    for cam in capture.cameras:
        for frame in capture.frames:
            labels = capture.read_mask(cam.name, frame)
            shifted = np.zeros_like(labels)
            shifted[:, 200:] = labels[:, :-200]
            labels = np.where((labels == 0) & (shifted == 1), 2, labels)
            (root / "masks" / cam.name / f"{frame:06d}.png").write_bytes(encode_label_png(labels))
    meta = json.loads((root / "capture.json").read_text())
    meta["players"] = [{"id": 1, "name": "one"}, {"id": 2, "name": "two"}]
    (root / "capture.json").write_text(json.dumps(meta))
    del cv2
    return root


def _previous(folder: Path, name: str = "result.json") -> tuple[Path, bytes]:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_bytes(b'{"the previous output": "must survive"}\n')
    return path, path.read_bytes()


def test_sigint_during_estimate_exits_130_at_once_and_keeps_the_previous_result(tmp_path, sample_path, walks_db):
    out, before = _previous(tmp_path / "out")
    rc, seconds, err = _interrupt(_cli("estimate", sample_path, "--out", out, "--database", walks_db.path,
                                       "--iterations", "60"), after=5.0)
    assert rc == 130, err
    assert seconds < 2.0, f"took {seconds:.1f} s to stop"
    assert "Traceback" not in err and "interrupted" in err
    assert out.read_bytes() == before
    assert _listing(out.parent) == {"result.json"}


def _children(pid: int) -> list[int]:
    """Live (not zombie) child processes of ``pid``, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        stat = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def test_sigint_to_the_parent_of_jobs_2_stops_every_worker(tmp_path, two_players, walks_db):
    out, before = _previous(tmp_path / "out")
    proc = subprocess.Popen(_cli("estimate", two_players, "--out", out, "--database", walks_db.path, "--jobs", "2",
                                 "--iterations", "60"), cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    workers = []
    while time.monotonic() < deadline and len(workers) < 2:  # wait until both players are being fitted
        workers = _children(proc.pid)
        time.sleep(0.2)
    assert len(workers) >= 2, "the two worker processes never started"
    time.sleep(2.0)
    assert proc.poll() is None
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)  # the parent alone, as `kill -INT` would
    _out, err = proc.communicate(timeout=60)
    seconds = time.monotonic() - sent
    assert proc.returncode == 130, err
    assert seconds < 2.0, f"took {seconds:.1f} s to stop"
    time.sleep(0.5)
    assert not [w for w in workers if _alive(w)], "workers outlived it"
    assert out.read_bytes() == before
    assert _listing(out.parent) == {"result.json"}


def test_sigint_while_the_blend_is_written(tmp_path, sample_path, walks_db):
    out = tmp_path / "out" / "result.json"
    blend, before = _previous(tmp_path / "out", "scene.blend")
    rc, seconds, err = _interrupt(_cli("estimate", sample_path, "--out", out, "--database", walks_db.path,
                                       "--stages", "initial", "--blend", blend), wait_for="wrote")
    # 130, or killed by the signal itself when it lands in the interpreter's exit, after every output is written
    # (Python restores the default disposition there; a shell reports that as 130 too)
    assert rc in (130, -signal.SIGINT), err
    assert seconds < 2.0, f"took {seconds:.1f} s to stop"
    assert "Traceback" not in err
    if rc == 130:
        assert blend.read_bytes() == before
    assert _listing(blend.parent) == {"result.json", "scene.blend"}  # no temporary, no .blend1


def test_kill_9_keeps_the_previous_result_and_the_next_run_clears_what_it_left(tmp_path, sample_path, walks_db):
    out, before = _previous(tmp_path / "out")
    rc, _seconds, _err = _interrupt(_cli("estimate", sample_path, "--out", out, "--database", walks_db.path,
                                         "--iterations", "60"), after=4.0, sig=signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert out.read_bytes() == before
    # a writer killed between its write and its rename leaves its temporary; make one with a dead writer's pid
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out.parent / f".result.{dead.pid}.x1y2z3.json"
    stale.write_text("half a result")
    done = subprocess.run(_cli("estimate", sample_path, "--out", out, "--database", walks_db.path, "--stages", "initial"),
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert _listing(out.parent) == {"result.json"}
    assert json.loads(out.read_text())["format"] == "spacetime-joints/1"
    assert oct(out.stat().st_mode & 0o777) == oct(0o666 & ~_umask()), "a result is as readable as any new file"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_sigint_during_a_parallel_database_build(tmp_path, walks_db):
    out = tmp_path / "db.stpdb"
    shutil.copytree(walks_db.path, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    clips = [f"data/mocap/cmu_mb/05_{k:02d}.bvh" for k in range(1, 9)]  # about a minute of rendering
    cmd = [sys.executable, "-m", "database_builder.build", "--clips", *clips, "--out", out, "--jobs", "2"]
    rc, seconds, err = _interrupt([str(c) for c in cmd], after=12.0)  # workers starting Blender
    assert rc == 130, err
    assert seconds < 2.0, f"took {seconds:.1f} s to stop"
    assert "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _listing(tmp_path) == {"db.stpdb", "db.stpdb.work"}  # no half-built database beside it


@pytest.mark.parametrize("after", [1.5, 4.0])  # while learning the backgrounds, and while tracking
def test_sigint_during_prepare_leaves_no_capture(tmp_path, sample_path, after):
    videos = [f"--video={c}={sample_path / 'footage' / (c + '.mp4')}" for c in ("cam_left", "cam_centre", "cam_right")]
    out = tmp_path / "prepared"
    code, seconds, err = _interrupt(_cli("prepare", *videos, "--calibration", sample_path / "capture.json",
                                         "--out", out), after=after)
    assert code == 130 and seconds < 2.0, err
    assert "Traceback" not in err
    assert _listing(tmp_path) == set()  # neither the capture nor its staging folder
