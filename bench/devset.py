"""The development set: the five independent captures of ``../shared/samples`` scored stage by stage.

    .venv/bin/python -m bench.devset [--database DB] [--captures s02_walk_3cam,...] [--window 5]

Their bodies are MakeHuman proxies unlike the template, their joints follow CMU's skeleton and their motion comes
from subject 2 and 09_01-09_04, so the database they are scored with holds those out (``bench.run.HELD_OUT``).
Beside every stage: the naive reference (a standing pose at the silhouettes' centroid, from the samples'
``reference_results``) and the coverage floor, the error of the database pose nearest the truth in every frame
(best heading, pelvis on pelvis) with the database's own bone lengths and with the subject's. No lookup can beat
the floor. ``bench.run`` puts these tables at the head of its report.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

SAMPLES = REPO.parent / "shared" / "samples"
DEV_CAPTURES = ["s02_walk_3cam", "s02_run_2cam", "s02_jump_3cam", "s09_run_3cam_exact", "s02_walk_2cam"]
QUICK_CAPTURES = ["s02_run_2cam", "s09_run_3cam_exact"]


def available(names=DEV_CAPTURES) -> list[Path]:
    """The development captures that are there (``../shared`` is beside a checkout in CI, not beside a user's)."""
    return [SAMPLES / n for n in names if (SAMPLES / n / "capture.json").is_file()]


def naive_reference(capture: Path) -> dict | None:
    """The reference scorer's output for the naive result (standing pose at the centroid), or None."""
    path = capture.parent / "reference_results" / f"{capture.name}.scores.jsonl"
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        row = json.loads(line)
        if row.get("result", "").endswith(".naive.json"):
            return row
    return None


def pelvis_relative_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F, 15) distances (m) of every joint of poses a from b (F, 15, 3), each pose relative to its own pelvis: what
    the pelvis-relative MPJPE averages (the pelvis counting 0)."""
    return np.linalg.norm((a - a[:, :1]) - (b - b[:, :1]), axis=-1)


def best_heading_turned(truth_rel: np.ndarray, cand_rel: np.ndarray) -> np.ndarray:
    """Candidates (N, 15, 3), pelvis-relative, each turned about the vertical axis by the angle that fits it best to
    one truth pose (15, 3) (closed form)."""
    a, b = cand_rel[..., :2], truth_rel[None, :, :2]
    dot = (a * b).sum(axis=(1, 2))
    cross = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).sum(axis=1)
    theta = np.arctan2(cross, dot)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x = c * cand_rel[..., 0] - s * cand_rel[..., 1]
    y = s * cand_rel[..., 0] + c * cand_rel[..., 1]
    return np.stack([x, y, cand_rel[..., 2]], axis=-1)


def _best_heading_errors(truth_rel: np.ndarray, cand_rel: np.ndarray) -> np.ndarray:
    """(N,) pelvis-relative MPJPE (m) of candidates (N, 15, 3) against one truth pose (15, 3), each turned about
    the vertical axis by the angle that fits it best (closed form), pelvis on pelvis."""
    return np.linalg.norm(best_heading_turned(truth_rel, cand_rel) - truth_rel[None], axis=-1).mean(axis=1)


def coverage_floor(db, truth: np.ndarray, block: int = 20000, per_frame: bool = False):
    """(mm, mm): mean over truth frames of the nearest database pose's pelvis-relative error, with the database's
    own bone lengths and with the subject's (the truth's mean lengths on the database pose's angles); with
    ``per_frame`` the two (F,) arrays of every frame's error (mm) instead of their means."""
    from addon.core.skeleton import FIT_SKELETON

    poses = db.angle_poses()
    own = FIT_SKELETON.forward(poses)
    subject_lengths = FIT_SKELETON.segment_lengths(truth).mean(axis=0)
    theirs = FIT_SKELETON.forward(poses.with_lengths(subject_lengths))
    out = []
    for cand in (own, theirs):
        rel = cand - cand[:, :1]
        best = np.full(len(truth), np.inf)
        for start in range(0, len(rel), block):
            chunk = rel[start:start + block]
            for t, pose in enumerate(truth):
                best[t] = min(best[t], _best_heading_errors(pose - pose[0], chunk).min())
        out.append(best * 1000 if per_frame else float(best.mean() * 1000))
    return out[0], out[1]


def frame_errors_mm(gt, fitted: dict, ids) -> np.ndarray:
    """Pelvis-relative error (mm, the 15 joints' mean, the pelvis counting 0) of the fit in every truth frame of
    the players ``ids`` in order, NaN where the fit has no such frame: the truth's frame order of coverage_floor."""
    out = []
    for p in ids:
        track, fit = gt.players[str(p)], fitted.get(str(p))
        errors = np.full(len(track.frames), np.nan)
        if fit is not None and len(fit.frames):
            frames, positions = np.asarray(fit.frames), np.asarray(fit.positions)
            at = np.clip(np.searchsorted(frames, track.frames), 0, len(frames) - 1)
            has = frames[at] == np.asarray(track.frames)
            truth = np.asarray(track.positions)[has]
            mine = positions[at[has]]
            errors[has] = pelvis_relative_distances(mine, truth).mean(axis=1) * 1000
        out.append(errors)
    return np.concatenate(out) if out else np.zeros(0)


def calibration_floor(capture_path: Path) -> float | None:
    """World MPJPE (mm) of the truth's own 2D joints (projected by the true cameras) triangulated with the capture's
    cameras: what the calibration alone costs, whatever the estimator (None without truth_cameras.json)."""
    from addon.core.capture.camera import Camera
    from addon.core.capture.format import Capture
    from addon.core.estimate.initial import triangulate
    from addon.core.results.joints import read_joints

    truth_path = capture_path / "truth_cameras.json"
    if not truth_path.is_file():
        return None
    capture = Capture.open(capture_path)
    true = {c["name"]: Camera.from_dict(c) for c in json.loads(truth_path.read_text())["cameras"]}
    gt = read_joints(capture_path / "gt.json")
    errors = []
    for track in gt.players.values():
        cams = [c for c in capture.cameras if c.name in true]
        uv = np.stack([true[c.name].project(track.positions) for c in cams], axis=1)  # (F, C, 15, 2)
        dirs = np.stack([c.rays(uv[:, k])[1] for k, c in enumerate(cams)], axis=1)
        X = triangulate(np.array([c.centre for c in cams]), dirs)
        errors.append(np.linalg.norm(X - track.positions, axis=-1).ravel())
    return float(np.concatenate(errors).mean() * 1000)


def energies(capture, db, player: int, result: dict) -> dict:
    """Eq. 4 per frame of the final fit and of the truth, on the same views and camera shifts: if the truth's is
    lower, the search is at fault, else the energy."""
    from addon.core.results.joints import read_joints
    from addon.core.estimate.optimise import prepare_views, sequence_energy
    from addon.core.estimate.pipeline import chosen_shifts

    init, final = result["initial"], result.get("optimise")
    if final is None or not len(init.frames):
        return {}
    gt = read_joints(Path(capture.root) / "gt.json").players[str(player)]
    keep = np.isin(init.frames, gt.frames)
    truth = gt.positions[np.searchsorted(gt.frames, init.frames[keep])]
    views = prepare_views(capture, player, init.frames[keep], (init.entries >= 0)[keep])
    shifts = chosen_shifts(init, result.get("consistency"))[keep]
    prior = np.asarray(db.pose_swing)[:, 1:]
    width = getattr(final, "body_width", 1.0)  # the truth on the fit's energy, the same capsules
    fit_e, _ = sequence_energy(init.frames[keep], final.positions[keep], shifts, views, prior, lengths=final.lengths,
                               fps=capture.fps, body_width=width)
    truth_e, _ = sequence_energy(init.frames[keep], truth, shifts, views, prior, fps=capture.fps, body_width=width)
    return {"fit": fit_e, "truth": truth_e}


def occlude(qs: list, width: int = 8, seed: int = 0) -> list:
    """The matching queries (:class:`~addon.core.estimate.matching.Query`) with a passing occluder: over a random
    half of each sequence's frames a band ``width`` cells wide (a silhouette is about 15) crosses the grid from left
    to right; its cells are possibly occluded and the silhouette there is hidden (the development captures have a
    single player, so their own masks have no occlusion). Shared by bench/bench_index.py and tests/test_index.py."""
    from addon.core.estimate.matching import Query

    rng = np.random.default_rng(seed)
    out = []
    for q in qs:
        grids, valid = q.grids.copy(), q.valid.copy()
        T, W = len(grids), grids.shape[2]
        span = max(1, T // 2)
        first = int(rng.integers(0, T - span + 1))
        for j, t in enumerate(range(first, first + span)):
            left = int(round(-width + (W + width) * (j + 0.5) / span))
            band = slice(max(0, left), max(0, left + width))
            grids[t, :, band] = False
            valid[t, :, band] = False
        out.append(Query(grids, valid, q.present & valid.reshape(T, -1).any(axis=1)))
    return out


def run_dev(db, captures: list[Path], window: int = 5, stages=("initial", "consistency", "optimise"),
            single_frame: bool = True, floors: bool = True, log=print, settings=None, matcher=None) -> dict:
    """Per capture: scores of every stage (and the single-frame lookup), naive reference, coverage floors, timings."""
    from dataclasses import replace

    from addon.core.capture.format import Capture
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score
    from addon.core.estimate.matching import Matcher
    from addon.core.estimate.pipeline import STORED_AS, estimate

    matcher = matcher or Matcher(db)  # the index loads once for every capture
    settings = settings or EstimateSettings()
    results = {}
    for path in captures:
        capture = Capture.open(path)
        gt = read_joints(path / "gt.json")
        ids = [int(p) for p in gt.players]
        n_frames = sum(len(gt.players[str(p)].frames) for p in ids)
        row = {"cameras": len(capture.cameras), "frames": len(capture.frames), "scores": {}, "seconds_per_player_frame": {}}
        if single_frame:
            started = time.perf_counter()
            single = estimate(capture, db, replace(settings, players=ids, stages=("initial",), window=1), matcher=matcher)
            row["seconds_per_player_frame"]["single_frame"] = (time.perf_counter() - started) / n_frames
            row["scores"]["single_frame"] = score(gt, JointsFile({p: PlayerTrack(r["initial"].frames, r["initial"].positions)
                                                                  for p, r in single.items()}))
        started = time.perf_counter()
        full = estimate(capture, db, replace(settings, players=ids, stages=stages, window=window), matcher=matcher)
        row["seconds_per_player_frame"]["pipeline"] = (time.perf_counter() - started) / n_frames
        for stage in stages:
            name = STORED_AS[stage]
            row["scores"][name] = score(gt, JointsFile({p: PlayerTrack(r[stage].frames, r[stage].positions)
                                                        for p, r in full.items()}))
        row["naive"] = naive_reference(path)
        if floors:
            truth = np.concatenate([gt.players[str(p)].positions for p in ids])
            floor_db, floor_subject = coverage_floor(db, truth, per_frame=True)
            row["floor_db_lengths_mm"], row["floor_subject_lengths_mm"] = float(floor_db.mean()), float(floor_subject.mean())
            if "optimise" in stages:  # issue 22, item 5: how often the fit goes below the nearest database pose
                final = frame_errors_mm(gt, {p: r["optimise"] for p, r in full.items()}, ids)
                fitted = np.isfinite(final)
                row["below_floor_share"] = float(np.mean(final[fitted] < floor_db[fitted])) if fitted.any() else None
        row["calibration_floor_mm"] = calibration_floor(path)
        if "optimise" in stages:
            row["energy"] = energies(capture, db, ids[0], full[str(ids[0])])
        row["raw"] = full
        results[path.name] = row
        log(f"{path.name}: " + ", ".join(f"{k} {v['rr_mpjpe_mm']:.1f}" for k, v in row["scores"].items())
            + (f" (naive {row['naive']['rr_mpjpe_mm']:.1f})" if row["naive"] else ""))
    return results


def table(results: dict) -> list[str]:
    """Markdown: one row per capture, pelvis-relative MPJPE of every stage beside the references."""
    stages = [s for s in ("single_frame", "initial", "consistent", "final") if any(s in r["scores"] for r in results.values())]
    head = ("| capture | cams | naive | floor (DB lengths) | floor (subject lengths) | "
            + " | ".join(stages) + " | PCK@150 final | flips arms / legs final | world MPJPE final (calibration floor) "
            "| eq. 4 fit / truth | s / player-frame |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in results.items():
        last = r["scores"][stages[-1]]
        naive = f"{r['naive']['rr_mpjpe_mm']:.1f}" if r.get("naive") else "-"
        floors = [f"{r[k]:.1f}" if k in r else "-" for k in ("floor_db_lengths_mm", "floor_subject_lengths_mm")]
        calib = f"{r['calibration_floor_mm']:.1f}" if r.get("calibration_floor_mm") is not None else "-"
        energy = f"{r['energy']['fit']:.3f} / {r['energy']['truth']:.3f}" if r.get("energy") else "-"
        lines.append(f"| {name} | {r['cameras']} | {naive} | {floors[0]} | {floors[1]} | "
                     + " | ".join(f"{r['scores'][s]['rr_mpjpe_mm']:.1f}" for s in stages)
                     + f" | {last['pck150']:.3f} | {last['flip_rate_arms']:.3f} / {last['flip_rate_legs']:.3f} | "
                     f"{last['mpjpe_mm']:.1f} ({calib}) | {energy} | {r['seconds_per_player_frame'].get('pipeline', 0):.3f} |")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, default=REPO / "bench" / "out" / "bench.stpdb")
    parser.add_argument("--captures", default=",".join(DEV_CAPTURES))
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--stages", default="initial,consistency,optimise")
    parser.add_argument("--no-floors", action="store_true")
    parser.add_argument("--json", type=Path, default=None, help="also write the scores here")
    args = parser.parse_args(argv)
    from addon.core.database.format import PoseDatabase

    captures = available(args.captures.split(","))
    if not captures:
        print(f"error: no development captures under {SAMPLES}", file=sys.stderr)
        return 2
    db = PoseDatabase.load(args.database)
    results = run_dev(db, captures, args.window, tuple(args.stages.split(",")), floors=not args.no_floors,
                      log=lambda line: print(line, file=sys.stderr))
    print("\n".join(table(results)))
    if args.json:
        args.json.write_text(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "raw"} for k, v in results.items()},
                                        indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
