"""``prepare`` against captures whose masks are known: segmentation IoU, player count, identity swaps, speed, and
(with ``--database``) the estimate on the prepared masks against the estimate on the shipped ones.

    .venv/bin/python -m bench.bench_prepare ../shared/samples/* [--database DB] [--out /tmp/prepared]

Per camera-frame IoU is that of each true player's pixels (shipped label k) with the pixels of the prepared player
matched to it (the prepared id that overlaps it most over the whole capture). An identity swap is a frame where a
true player's best-overlapping prepared id is not the one matched to it. Note that shipped masks of the
development set carry their generator's mask noise (a fifth of the camera-frames eroded by 1 px, a fifth dilated),
so even the clean silhouette scores below 1 there: ``iou_tolerant_mean`` takes, per camera-frame, the best IoU
against the truth as shipped, eroded by 1 px and dilated by 1 px. On a capture from ``bench.generate`` with clean
masks, the clean masks score 0.923 against a copy with that noise applied.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from addon.core.capture.format import Capture  # noqa: E402


def main(argv=None) -> int:
    from addon.core.capture.prepare import PrepareSettings, mask_agreement, prepare

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("captures", nargs="+", type=Path, help="capture folders with footage/ and true masks")
    parser.add_argument("--database", type=Path, help="also run estimate on both mask sets (a held-out database)")
    parser.add_argument("--out", type=Path, help="keep the prepared captures here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, help="write the table as JSON")
    parser.add_argument("--segmenter", choices=["pitch", "person", "person-selfie"], default="pitch",
                        help="person-selfie: the previous person segmenter (MediaPipe's selfie model), to compare")
    parser.add_argument("--perturb", choices=["erode", "dilate"], default=None,
                        help="instead of preparing from footage, compare with the shipped masks every silhouette of "
                             "which is eroded (dilated) by 1 px: how far the estimate moves for a 1-px mask change")
    args = parser.parse_args(argv)
    out_root = args.out or Path(tempfile.mkdtemp(prefix="prepared-"))
    out_root.mkdir(parents=True, exist_ok=True)
    rows = []
    for root in args.captures:
        truth = Capture.open(root)
        videos = {c: truth.root / "footage" / f"{c}.mp4" for c in truth.camera_names}
        if not all(p.is_file() for p in videos.values()):
            print(f"{root.name}: no footage/*.mp4, skipped")
            continue
        target = out_root / root.name
        if target.exists():
            import shutil

            shutil.rmtree(target)
        start = time.perf_counter()
        if args.perturb:
            report = perturbed_copy(truth, target, args.perturb)
        else:
            report = prepare(videos, truth.cameras, target, PrepareSettings(segmenter=args.segmenter,
                                                                            frame_start=truth.frame_start))
        seconds = time.perf_counter() - start
        prepared = Capture.open(target)
        row = {"capture": root.name, "seconds": round(seconds, 2), "frames": report["frames"],
               "cameras": len(truth.cameras), "segmenter": args.segmenter, **mask_agreement(truth, prepared)}
        if args.database:
            row.update(compare_estimates(truth, prepared, args.database, row["match"]))
        rows.append(row)
        print(json.dumps(row), flush=True)
    if rows:
        print(f"mean IoU {np.mean([r['iou_mean'] for r in rows]):.3f} (against the truth +-1 px: "
              f"{np.mean([r['iou_tolerant_mean'] for r in rows]):.3f}); swaps {sum(r['swaps'] for r in rows)}; "
              f"players right in {sum(r['players_true'] == r['players_found'] for r in rows)}/{len(rows)}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def perturbed_copy(truth, target: Path, how: str, share: float = 1.0, seed: int = 0) -> dict:
    """A copy of a capture whose player silhouettes are eroded or dilated by one pixel (``how``: "erode", "dilate",
    or "either" for a coin toss per camera-frame), in a random ``share`` of the camera-frames (all by default)."""
    import shutil

    import cv2

    shutil.copytree(truth.root, target, ignore=shutil.ignore_patterns("masks"))
    copy = Capture.open(target, check=False)
    kernel = np.ones((3, 3), np.uint8)
    rng = np.random.default_rng(seed)
    changed = 0
    for cam in truth.camera_names:
        (target / "masks" / cam).mkdir(parents=True)
        for f in truth.frames:
            labels = truth.read_mask(cam, f)
            out = labels.copy()
            pick, toss = rng.random(), rng.random()
            if pick < share:
                changed += 1
                way = how if how != "either" else ("erode" if toss < 0.5 else "dilate")
                for p in truth.players:
                    mine = (labels == p.id).astype(np.uint8)
                    if way == "erode":
                        out[(mine > 0) & (cv2.erode(mine, kernel) == 0)] = 0
                    else:
                        out[(cv2.dilate(mine, kernel) > 0) & (labels == 0)] = p.id
            copy.write_mask(cam, f, out)
    return {"frames": len(truth.frames), "camera_frames_changed": changed}


def compare_estimates(truth, prepared, database: Path, match: dict) -> dict:
    """Pelvis-relative distance between the estimates on the two mask sets, and each one's error against gt."""
    from addon.core.database.format import PoseDatabase
    from addon.core.results.joints import read_joints
    from addon.core.results.metrics import score
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings

    db = PoseDatabase.load(database)
    out = {}
    fits = {}
    for name, capture, pids in (("shipped", truth, [p.id for p in truth.players]),
                                ("prepared", prepared, [v for v in match.values() if v is not None])):
        fits[name] = estimate(capture, db, EstimateSettings(players=pids))
    gt = read_joints(truth.root / "gt.json") if (truth.root / "gt.json").is_file() else None
    diffs = []
    for tid, oid in match.items():
        a, b = fits["shipped"].get(str(tid)), fits["prepared"].get(str(oid)) if oid is not None else None
        if a is None or b is None:
            continue
        diffs.append(fit_distance(_last_stage(a), _last_stage(b))[0])
    out["rr_between_mm"] = round(float(np.mean(diffs)), 1) if diffs else None
    if gt is not None:
        from addon.core.results.joints import JointsFile, PlayerTrack

        for name in fits:
            ids = {int(t): o for t, o in match.items()} if name == "prepared" else {int(t): int(t) for t in match}
            tracks = {}
            for tid, oid in ids.items():
                fit = fits[name].get(str(oid))
                if fit is not None:
                    frames, pos = _final(fit)
                    tracks[str(tid)] = PlayerTrack(frames, pos)
            out[f"rr_{name}_mm"] = round(score(gt, JointsFile(tracks))["rr_mpjpe_mm"], 1)
    return out


def _last_stage(by_stage):
    """A pipeline result's last stage."""
    return by_stage["optimise"] if "optimise" in by_stage else by_stage[list(by_stage)[-1]]


def _final(by_stage):
    """(frames, positions) of a pipeline result's last stage."""
    last = _last_stage(by_stage)
    return np.asarray(last.frames), np.asarray(last.positions)


def fit_distance(a, b) -> tuple[float, float]:
    """Mean joint distance in mm between two fits of one player (pelvis-relative, world) over their common frames."""
    from bench.devset import pelvis_relative_distances

    a_frames, b_frames = np.asarray(a.frames), np.asarray(b.frames)
    common = np.intersect1d(a_frames, b_frames)
    if not len(common):
        return float("nan"), float("nan")
    pa = np.asarray(a.positions)[np.searchsorted(a_frames, common)]
    pb = np.asarray(b.positions)[np.searchsorted(b_frames, common)]
    world = np.linalg.norm(pa - pb, axis=-1).mean() * 1000
    relative = pelvis_relative_distances(pa, pb).mean() * 1000
    return float(relative), float(world)


if __name__ == "__main__":
    sys.exit(main())
