"""The fuzz suite: hundreds of hostile inputs through the real command line (tests/fuzz_cases.py).

Every case must end in exit 0 with a plausible output, or exit 2 with one line naming the file and the problem:
no traceback, no hang (60 s), and no file touched outside the command's output. Input no real camera could give
must be rejected, and cameras that disagree with each other named in a warning. The cases run in forked children
of one warm process (tests/fuzz_server.py), two at a time.
"""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fuzz_cases import Sandbox, all_cases

ROOT = Path(__file__).resolve().parent.parent
# lines a failing command may print before its error: progress (TextProgress) and warnings
PROGRESS = re.compile(r"^[\w .-]+: \d+/\d+ \(\d+ %\)")
FRAMES = 8  # frames of the base capture: enough for eq. 1's window, short enough to fit in a second


def _snapshot(root: Path) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            try:
                st = path.lstat()
            except OSError:
                continue
            out[str(path)] = (st.st_size, st.st_mtime_ns, st.st_mode)
    return out


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory, sample_path, walks_db):
    """The base capture (the sample's first frames, no footage), a result fitted on it, and the walks database."""
    from addon.core.results.joints import read_joints, write_joints
    from addon.core.estimate.pipeline import run
    from addon.core.estimate.settings import EstimateSettings

    root = tmp_path_factory.mktemp("fuzz")
    base = root / "base"
    capture = base / "capture"
    meta = json.loads((sample_path / "capture.json").read_text())
    meta["frame_end"] = meta["frame_start"] + FRAMES - 1
    for cam in meta["cameras"]:
        (capture / "masks" / cam["name"]).mkdir(parents=True)
        for frame in range(meta["frame_start"], meta["frame_end"] + 1):
            shutil.copy(sample_path / "masks" / cam["name"] / f"{frame:06d}.png", capture / "masks" / cam["name"])
    (capture / "capture.json").write_text(json.dumps(meta))
    result = base / "result.json"
    run(capture, result, walks_db.path, EstimateSettings(stages=("initial", "consistency", "optimise")))
    gt = read_joints(sample_path / "gt.json")
    for track in gt.players.values():
        keep = track.frames <= meta["frame_end"]
        track.frames, track.positions = track.frames[keep], track.positions[keep]
    write_joints(base / "gt.json", gt)
    return Sandbox(root / "cases", capture, result, Path(walks_db.path), base / "gt.json")


def test_fuzz_suite(sandbox, tmp_path):
    from addon.core.results.joints import read_joints

    cases = all_cases(sandbox)
    assert len(cases) >= 300, len(cases)
    logs = tmp_path / "logs"
    logs.mkdir()
    guarded = [sandbox.root, sandbox.capture.parent, sandbox.database]
    before = {str(r): _snapshot(r) for r in guarded}
    listing = (tmp_path / "cases.json")
    listing.write_text(json.dumps([c.to_dict(logs, i) for i, c in enumerate(cases)]))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    subprocess.run([sys.executable, str(ROOT / "tests" / "fuzz_server.py"), str(listing), str(tmp_path / "results.json"),
                    "--jobs", "2", "--timeout", "60"], check=True, env=env, timeout=3000)
    outcomes = json.loads((tmp_path / "results.json").read_text())
    after = {str(r): _snapshot(r) for r in guarded}

    changed = [Path(p) for root in guarded for p in set(before[str(root)]) | set(after[str(root)])
               if before[str(root)].get(p) != after[str(root)].get(p)]
    changed_in: dict[str, list[Path]] = {}  # case folder -> what changed inside it
    problems = []
    for path in changed:
        if sandbox.root in path.parents and path != sandbox.root:
            owner = sandbox.root / path.relative_to(sandbox.root).parts[0]
            if owner != path:
                changed_in.setdefault(str(owner), []).append(path)
        else:
            problems.append(f"a case touched the shared input {path}")
    for i, (case, outcome) in enumerate(zip(cases, outcomes)):
        err = (logs / f"{i:04d}.err").read_text(errors="replace")
        out = (logs / f"{i:04d}.out").read_text(errors="replace")
        lines = [line for line in err.splitlines()
                 if line.strip() and not PROGRESS.match(line) and not line.startswith("warning:")]
        rc = outcome["rc"]
        where = f"{case.name}: {' '.join(case.argv)[:160]}"
        if outcome["hang"]:
            problems.append(f"{where}: hung ({outcome['seconds']} s)")
            continue
        if "Traceback" in err or rc not in (0, 2) and not (case.argv[:1] == ["score"] and rc == 1 and "FAILED" in out):
            problems.append(f"{where}: exit {rc}: {err.strip().splitlines()[-1] if err.strip() else out[-200:]}")
            continue
        if rc == 2:
            if len(lines) != 1 or "error" not in lines[0]:
                problems.append(f"{where}: exit 2 with {len(lines)} lines: {err[:300]!r}")
            elif case.mentions and not any(m in lines[0] for m in case.mentions):
                problems.append(f"{where}: the error names none of {case.mentions}: {lines[0]}")
            if case.expect == "ok":
                problems.append(f"{where}: should succeed: {lines[0] if lines else ''}")
        elif rc == 0:
            if re.search(r"\w+Warning:", err):  # a numpy or Python warning: a value went through unchecked
                problems.append(f"{where}: exit 0 but warned: {err.strip()[-200:]}")
            if case.expect == "error":
                problems.append(f"{where}: exit 0 for input that must be rejected")
            warned = [line for line in err.splitlines() if line.startswith("warning:")]
            if case.warns and not any(w in line for line in warned for w in case.warns):
                problems.append(f"{where}: exit 0 without a warning naming {' or '.join(case.warns)}: {warned}")
            if case.result and Path(case.result).exists():
                try:
                    read_joints(case.result)
                except Exception as exc:  # noqa: BLE001
                    problems.append(f"{where}: its result does not read back: {exc}")
        allowed = [Path(o) for o in case.outputs]
        for path in changed_in.pop(case.cwd, []):
            if not any(path == o or o in path.parents for o in allowed):
                problems.append(f"{where}: touched {path}")
    stray = [p for p in after[str(sandbox.root)] if Path(p).parent == sandbox.root and not Path(p).name.startswith("case")]
    problems += [f"a case wrote {p} outside its folder" for p in stray]
    print(f"{len(cases)} fuzz cases, {len(problems)} problems")
    if os.environ.get("FUZZ_REPORT"):  # every case's outcome, for reading what the suite saw
        Path(os.environ["FUZZ_REPORT"]).write_text("\n".join(
            f"{c.name}\t{o['rc']}\t{(logs / f'{i:04d}.err').read_text(errors='replace').strip()[-200:]!r}"
            for i, (c, o) in enumerate(zip(cases, outcomes))) + "\n")
    assert not problems, f"{len(problems)} of {len(cases)} cases failed:\n" + "\n".join(problems[:80])
