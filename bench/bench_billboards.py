"""Articulated billboards against one flat billboard in a held-out camera, on bodies of varied proportions (issue 24).

    .venv/bin/python -m bench.bench_billboards                   # bench/out/billboards.md (10 seeds, 6 frames: 2-4 minutes)
    .venv/bin/python -m bench.bench_billboards --seeds 1,2 --frames 4 --out /tmp/bb_bench

Per seed: a synthetic broadcast capture (``addon.synthesis``, three cameras 40-60 m away, the body's proportions and
build drawn from the seed, CMU 02_01 walking, its start in the clip moved by the seed). The middle camera is held
out: the billboards come from the two outer ones (exact calibration), the middle one's mask and footage are the
truth render of the novel view. The joints are the truth's (the billboard method alone) and the pipeline's fit
(``python -m addon.cli estimate`` on a database of four walking clips that holds subject 2 out, built once into the
output folder). Every frame is scored: novel-view IoU with the truth's silhouette and the mean absolute colour
error (0-255, RGB) over the pixels both cover, for

- ``articulated``: :func:`addon.core.results.billboards.novel_view` (the two nearest cameras blended, planes turned
  halfway between source and novel camera, each part's whole layer);
- ``flat``: one billboard through the pelvis facing each source, from the same two cameras with the same blending;
- ``flat, 1 camera``: the flat card of the nearest camera only (the baseline of issue 13's note);
- the articulated billboards as they were before issue 24 (nearest camera, planes facing it, seen pixels only) and
  with one change at a time (truth joints only): what each part of the fix is worth.

Writes ``billboards.md`` (beside ``--out``, i.e. ``bench/out/billboards.md`` by default) and ``results.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
os.environ.setdefault("BLENDER_USER_RESOURCES", str(REPO / ".cache" / "blender-user"))

PY = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").is_file() else sys.executable
DB_CLIPS = ["data/mocap/cmu_mb/07_01.bvh", "data/mocap/cmu_mb/08_01.bvh", "data/mocap/cmu_mb/07_04.bvh",
            "data/mocap/cmu_mb/09_05.bvh"]  # walking, subject 2 (the captures' motion) held out
CLIP = "data/mocap/cmu_mb/02_01.bvh"
CAMERA_KEYS = ("name", "width", "height", "K", "dist", "R", "t")
HELD_OUT_CAMERA = "cam_centre"
# method: novel_view options
BEFORE = "before issue 24"
METHODS = {
    "articulated": {},
    "flat": {"flat": True},
    "flat, 1 camera": {"flat": True, "sources": 1},
    BEFORE: {"sources": 1, "facing": "source", "hidden": False},  # 1 camera, planes facing it, seen pixels only
}
ABLATION = {  # one change at a time from the billboards before issue 24
    "+ planes turned halfway to the novel camera": {"sources": 1, "facing": "between", "hidden": False},
    "+ hidden part layers": {"sources": 1, "facing": "between", "hidden": True},
    "+ two cameras blended (= articulated)": {},
    "two cameras, facing the source": {"facing": "source"},
    "flat, turned halfway": {"flat": True, "facing": "between"},
}


def build_database(path: Path) -> None:
    cmd = [PY, "-m", "database_builder.build", "--clips", *DB_CLIPS, "--azimuths", "12", "--elevations", "12,28",
           "--out", str(path)]
    print("$", " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL)  # a no-op when up to date


def make_capture(seed: int, frames: int, path: Path) -> Path:
    """The capture of one seed with the held-out camera dropped from capture.json (its files stay as truth)."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    # the seed moves the start in the clip too (0-1.8 s), so that the seeds see different phases of the walk
    player = PlayerSpec(1, CLIP, heading_deg=40.0, start_time=0.2 * (seed % 10))
    spec = CaptureSpec([player], n_frames=frames, n_cameras=3, seed=seed, footage="images", vary_bodies=True)
    made = path / "spec.json"
    if not made.is_file() or json.loads(made.read_text()) != repr(spec):  # rendered again when the settings change
        generate_capture(spec, path)
        (path / "spec.json").write_text(json.dumps(repr(spec)))
    truth = {c["name"]: c for c in json.loads((path / "truth_cameras.json").read_text())["cameras"]}
    meta = json.loads((path / "capture.json").read_text())
    meta["cameras"] = [{k: truth[n][k] for k in CAMERA_KEYS} for n in truth if n != HELD_OUT_CAMERA]
    (path / "capture.json").write_text(json.dumps(meta, indent=1))
    return path


def fit(capture: Path, database: Path, out: Path, stages: str) -> float:
    started = time.time()
    cmd = [PY, "-m", "addon.cli", "estimate", str(capture), "--out", str(out), "--database", str(database),
           "--players", "1", "--stages", stages]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return time.time() - started


def score(view, truth_mask: np.ndarray, truth_rgb: np.ndarray) -> tuple[float, float]:
    both = view.mask & truth_mask
    iou = both.sum() / max((view.mask | truth_mask).sum(), 1)
    colour = np.abs(view.rgb[both].astype(np.int16) - truth_rgb[both]).mean() if both.any() else float("nan")
    return float(iou), float(colour)


def run_seed(seed: int, args, template, database: Path) -> dict:
    import cv2

    from addon.core.capture.camera import Camera
    from addon.core.capture.format import Capture, read_label_png
    from addon.core.results.billboards import export, novel_view
    from addon.core.results.joints import read_joints

    root = args.out / f"seed{seed}"
    capture_path = make_capture(seed, args.frames, root / "capture")
    capture = Capture.open(capture_path)
    fit_seconds = fit(capture_path, database, root / "fit.json", args.stages)
    truth = {c["name"]: c for c in json.loads((capture_path / "truth_cameras.json").read_text())["cameras"]}
    novel = Camera.from_dict({k: truth[HELD_OUT_CAMERA][k] for k in CAMERA_KEYS})
    body = read_joints(capture_path / "gt.json").extra["bodies"]["1"]
    row = {"seed": seed, "fit_seconds": round(fit_seconds, 1), "body": body}
    for joints_name, result in (("truth", capture_path / "gt.json"), ("fit", root / "fit.json")):
        joints = read_joints(result)
        boards = export(capture, joints, template, root / f"boards_{joints_name}")
        methods = dict(METHODS, **(ABLATION if joints_name == "truth" else {}))
        scores = {m: [] for m in methods}
        for frame in joints.players["1"].frames:
            frame = int(frame)
            truth_mask = read_label_png(capture_path / "masks" / HELD_OUT_CAMERA / f"{frame:06d}.png") == 1
            truth_rgb = cv2.cvtColor(cv2.imread(str(capture_path / "footage" / HELD_OUT_CAMERA / f"{frame:06d}.png")),
                                     cv2.COLOR_BGR2RGB)
            for method, options in methods.items():
                scores[method].append(score(novel_view(boards, "1", frame, novel, **options), truth_mask, truth_rgb))
        row[joints_name] = {m: {"iou": float(np.mean([s[0] for s in v])),
                                "colour": float(np.nanmean([s[1] for s in v]))} for m, v in scores.items()}
        if joints_name == "fit":
            gt = read_joints(capture_path / "gt.json").players["1"]
            fitted = joints.players["1"]
            at = np.searchsorted(gt.frames, fitted.frames)
            row["fit_mpjpe_mm"] = float(1000 * np.linalg.norm(fitted.positions - gt.positions[at], axis=-1).mean())
    return row


def report(rows: list, args, seconds: float) -> str:
    lines = ["# Articulated billboards against one flat billboard (issue 24)", "",
             f"`python -m bench.bench_billboards --seeds {args.seeds} --frames {args.frames} --stages {args.stages}`: "
             f"{len(rows)} seeds of varied bodies, {args.frames} frames each, CMU 02_01 walking. Billboards from the "
             f"two outer cameras of three, scored in the held-out middle one (about 47 degrees from each) against its "
             f"truth render: IoU of the silhouettes, and the mean absolute RGB error (0-255) over the pixels both "
             f"cover. Joints: the truth's, and the pipeline's fit on a walking database that holds subject 2 out "
             f"(its mean joint error in brackets). {seconds:.0f} s in all.", "",
             "| seed | joints | articulated IoU | flat IoU | before issue 24 IoU | articulated - flat | "
             "articulated colour | flat colour | flat, 1 camera colour | before issue 24 colour |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        for joints in ("truth", "fit"):
            m = row[joints]
            label = joints if joints == "truth" else f"fit ({row['fit_mpjpe_mm']:.0f} mm)"
            lines.append(f"| {row['seed']} | {label} | {m['articulated']['iou']:.3f} | {m['flat']['iou']:.3f} | "
                         f"{m[BEFORE]['iou']:.3f} | {m['articulated']['iou'] - m['flat']['iou']:+.3f} | "
                         f"{m['articulated']['colour']:.1f} | {m['flat']['colour']:.1f} | "
                         f"{m['flat, 1 camera']['colour']:.1f} | {m[BEFORE]['colour']:.1f} |")
    lines.append("")
    lines.append("The flat card's silhouette is the nearer camera's with one camera or two (the blending shows the "
                 "nearer camera's coverage), its colour blends both.")
    for joints in ("truth", "fit"):
        margins = [r[joints]["articulated"]["iou"] - max(r[joints]["flat"]["iou"], r[joints]["flat, 1 camera"]["iou"])
                   for r in rows]
        lines.append("")
        lines.append(f"{joints} joints: articulated above the better flat card by {min(margins):+.3f} to "
                     f"{max(margins):+.3f} IoU (mean {np.mean(margins):+.3f}); at least +0.05 on "
                     f"{sum(m >= 0.05 for m in margins)} of {len(margins)} seeds.")
    lines += ["", "## One change at a time (truth joints, mean over the seeds)", "",
              "| billboards | IoU | colour |", "|---|---:|---:|"]
    for method in [BEFORE, *ABLATION, "flat", "flat, 1 camera"]:
        lines.append(f"| {method} | {np.mean([r['truth'][method]['iou'] for r in rows]):.3f} | "
                     f"{np.mean([r['truth'][method]['colour'] for r in rows]):.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="1,2,3,4,5,6,7,8,9,10", help="comma-separated capture seeds")
    parser.add_argument("--frames", type=int, default=6, help="frames per capture")
    parser.add_argument("--stages", default="initial,consistency,optimise", help="the fit's stages (estimate --stages)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "billboards")
    args = parser.parse_args(argv)
    from addon.core.atomic import write_text
    from addon.core.database.format import PoseDatabase
    from addon.core.database.template import template_from_database

    started = time.time()
    args.out.mkdir(parents=True, exist_ok=True)
    database = args.out / "walks.stpdb"
    build_database(database)
    template = template_from_database(PoseDatabase.load(database))
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        rows.append(run_seed(seed, args, template, database))
        ious = {j: ", ".join(f"{m} {rows[-1][j][m]['iou']:.3f}" for m in METHODS) for j in ("truth", "fit")}
        print(f"seed {seed}: IoU with truth joints {ious['truth']}; fitted {ious['fit']}", file=sys.stderr, flush=True)
    text = report(rows, args, time.time() - started)
    write_text(args.out / "results.json", json.dumps(rows, indent=1))
    write_text(args.out.parent / f"{args.out.name}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
