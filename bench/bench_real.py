"""Real footage end to end, as a user runs it: prepare, estimate with the default database, overlay.

    .venv/bin/python -m bench.bench_real [--footage tests/data/real_lab_4cam] [--work bench/out/real]
        [--database DB] [--out bench/out/real.md]

Needs the person segmenter (`make person-segmenter`) and a database (`make database`). Without truth, it measures
what the overlays show: per camera the share of the fitted joints (projected with the fit's camera shifts) that land
on the person's silhouette, and of the bones' midpoints, so "the skeleton is on the person" is a number. Also the
players found, the share of the player's camera-frames labelled unknown, and the seconds of each command.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _run(args: list[str]) -> float:
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "addon.cli", *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args[:1])} failed: {done.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - started


def on_the_person(capture_path: Path, result_path: Path, tolerance: float = 0.02) -> dict:
    """Per camera: the share of joints and bone midpoints on the player's silhouette (within ``tolerance`` of the
    silhouette's height), over every fitted frame."""
    import cv2

    from addon.core.capture.format import Capture
    from addon.core.results.joints import read_joints
    from addon.core.skeleton import FIT_SKELETON

    capture = Capture.open(capture_path)
    result = read_joints(result_path)
    out = {}
    for pid, track in result.players.items():
        final = track.extra.get("final", {})
        shifts = np.asarray(final.get("shifts", np.zeros((len(track.frames), len(capture.cameras), 2))))
        names = capture.camera_names
        parents = FIT_SKELETON.parents[1:]
        for c, name in enumerate(names):
            cam = capture.camera(name)
            hits_j, hits_b = [], []
            for f, frame in enumerate(track.frames):
                mask = capture.read_mask(name, int(frame)) == int(pid)
                rows = np.flatnonzero(mask.any(axis=1))
                if len(rows) == 0:
                    continue
                radius = max(1, int(round(tolerance * (rows[-1] - rows[0] + 1))))
                grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)) > 0
                joints = track.positions[f]
                mids = 0.5 * (joints[1:] + joints[parents])
                for points, hits in ((joints, hits_j), (mids, hits_b)):
                    uv = np.round(cam.project(points) + shifts[f, c]).astype(int)
                    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
                    on = np.zeros(len(uv), bool)
                    on[inside] = grown[uv[inside, 1], uv[inside, 0]]
                    hits.append(on[inside])  # a joint beyond the frame border is not judged
            out[f"{pid}/{name}"] = {"joints": float(np.concatenate(hits_j).mean()) if hits_j else float("nan"),
                                    "bones": float(np.concatenate(hits_b).mean()) if hits_b else float("nan")}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--footage", type=Path, default=ROOT / "tests" / "data" / "real_lab_4cam")  # a copy of ../shared/samples/real_lab_4cam
    parser.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "real")
    parser.add_argument("--database", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "real.md")
    args = parser.parse_args(argv)
    videos = sorted((args.footage / "videos").glob("*.mp4"))
    calibration = next((args.footage / "calibration").glob("*"))
    capture = args.work / "capture"
    if capture.exists():
        import shutil

        shutil.rmtree(capture)
    args.work.mkdir(parents=True, exist_ok=True)
    seconds = {}
    seconds["prepare"] = _run(["prepare", *[a for v in videos for a in ("--video", f"{v.stem}={v}")],
                               "--calibration", str(calibration), "--out", str(capture), "--segmenter", "person",
                               "--fit-footage", "pad"])
    doc = json.loads((capture / "capture.json").read_text())
    players = [p["id"] for p in doc["players"]]
    from addon.core.capture.format import Capture

    cap = Capture.open(capture)
    unknown = {}
    for pid in players:
        seen = merged = 0
        for name in cap.camera_names:
            for frame in cap.frames:
                labels = cap.read_mask(name, frame)
                mine, other = (labels == pid).sum(), (labels == 255).sum()
                seen += bool(mine or other)
                merged += bool(other and not mine)
        unknown[pid] = merged / max(seen, 1)
    result = args.work / "result.json"
    estimate = ["estimate", str(capture), "--out", str(result)] + (["--database", str(args.database)] if args.database else [])
    seconds["estimate"] = _run(estimate)
    seconds["overlay"] = _run(["overlay", str(capture), str(result), "--out", str(args.work / "overlays"),
                               "--frames", "1,25,50,75,100"])
    shares = on_the_person(capture, result)
    lines = [f"# Real footage end to end: {args.footage.name}", "",
             f"- players found: {len(players)}; camera-frames of each labelled unknown: "
             + ", ".join(f"player {p}: {100 * u:.1f} %" for p, u in unknown.items()),
             f"- seconds: prepare {seconds['prepare']:.1f}, estimate {seconds['estimate']:.1f} "
             f"({seconds['estimate'] / max(len(cap.frames), 1):.2f} per frame, {len(cap.camera_names)} cameras), "
             f"overlay {seconds['overlay']:.1f}", "",
             "| player / camera | joints on the silhouette | bone midpoints on it |", "|---|---|---|"]
    lines += [f"| {k} | {v['joints']:.3f} | {v['bones']:.3f} |" for k, v in shares.items()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
