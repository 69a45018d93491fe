"""Runs fuzz cases of the command line in forked children of one warm process (see tests/test_fuzz.py).

    python tests/fuzz_server.py CASES.json RESULTS.json [--jobs 2] [--timeout 60]

Importing numpy, OpenCV, SciPy and the add-on once and forking a child per case makes a case cost milliseconds
instead of the second a fresh interpreter takes, and keeps each case isolated: its own working directory, its own
stdout and stderr files, a memory limit (a case that would exhaust memory fails instead of taking the machine) and
a wall-clock limit (a hang is killed and reported as one). Nothing here imports bpy: a case that needs Blender
imports it in its own child.
"""
from __future__ import annotations

import json
import os
import resource
import signal
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MEMORY_LIMIT = 6 << 30  # bytes of address space per case


def _warm_imports():
    import cv2  # noqa: F401
    import numpy  # noqa: F401
    import scipy.optimize  # noqa: F401

    from addon import cli  # noqa: F401
    from addon.core.capture import format as capture
    from addon.core.estimate import consistency, initial, matching, optimise, pipeline
    from addon.core.database import format as database
    from addon.core.results import joints  # noqa: F401


def _child(case: dict) -> None:
    """In the forked child: run one case and _exit with its status (never returns)."""
    rc = 1
    try:
        os.setpgid(0, 0)  # its own process group, so a timeout kills what it started too
        os.chdir(case["cwd"])
        out = os.open(case["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        err = os.open(case["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(out, 1)
        os.dup2(err, 2)
        if case.get("memory_limit", True):
            resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
        from addon import cli

        rc = cli.main(case["argv"])
    except SystemExit as exc:  # argparse
        rc = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # noqa: BLE001 - a traceback is what the fuzzer looks for
        traceback.print_exc()
        rc = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(rc if isinstance(rc, int) else 1)


def run_cases(cases: list[dict], jobs: int, timeout: float) -> list[dict]:
    results = [None] * len(cases)
    running: dict[int, tuple[int, float]] = {}  # pid -> (case index, start)
    pending = list(range(len(cases)))
    while pending or running:
        while pending and len(running) < jobs:
            i = pending.pop(0)
            pid = os.fork()
            if pid == 0:
                _child(cases[i])
            running[pid] = (i, time.monotonic())
        time.sleep(0.005)
        for pid, (i, started) in list(running.items()):
            done, status = os.waitpid(pid, os.WNOHANG)
            elapsed = time.monotonic() - started
            if done == 0 and elapsed > timeout:
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                os.waitpid(pid, 0)
                results[i] = {"rc": None, "hang": True, "seconds": round(elapsed, 2)}
                del running[pid]
            elif done:
                rc = os.waitstatus_to_exitcode(status)
                results[i] = {"rc": rc, "hang": False, "seconds": round(elapsed, 2)}
                del running[pid]
                try:  # a case's own children (--jobs) must not outlive it
                    os.killpg(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
    return results


def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("cases", type=Path)
    parser.add_argument("results", type=Path)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    _warm_imports()
    cases = json.loads(args.cases.read_text())
    results = run_cases(cases, args.jobs, args.timeout)
    args.results.write_text(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
