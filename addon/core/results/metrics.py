"""The benchmark metrics of the capture format, exactly as ``capture-format.md`` states them.

MPJPE (world, no alignment), root-relative MPJPE (each pose minus its own
pelvis, the pelvis counting as 0 in the mean over 15 joints), PCK@150 (share of
joints within 150 mm, world), flip rates of arms and legs (share of frames in
which swapping the result's left and right elbow and wrist, or knee and
ankle, lowers those joints' summed error) and coverage. A frame missing from
the result is scored with the player's nearest fitted pose held in its place
(the earlier one on a tie); a player missing from the result is a failure.
"""
from __future__ import annotations

import numpy as np

from .joints import JointsFile
from ..skeleton import FIT_JOINTS, FIT_SKELETON

PCK_THRESHOLD_MM = 150.0
_PELVIS = FIT_JOINTS.index("pelvis")


def _filled(gt_frames: np.ndarray, frames: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Result positions at every gt frame, holding the nearest fitted frame where one is missing."""
    right = np.clip(np.searchsorted(frames, gt_frames), 0, len(frames) - 1)
    left = np.clip(right - 1, 0, len(frames) - 1)
    take_left = np.abs(gt_frames - frames[left]) <= np.abs(frames[right] - gt_frames)
    return positions[np.where(take_left, left, right)]


def _flip_frames(gt: np.ndarray, res: np.ndarray, pairs) -> np.ndarray:
    left = [a for a, _ in pairs]
    right = [b for _, b in pairs]
    joints = left + right
    err = np.linalg.norm(res[:, joints] - gt[:, joints], axis=-1).sum(axis=1)
    swapped = res[:, right + left]
    err_swapped = np.linalg.norm(swapped - gt[:, joints], axis=-1).sum(axis=1)
    return err_swapped < err


def _summary(errors: np.ndarray, rr_errors: np.ndarray, flips_arms: np.ndarray, flips_legs: np.ndarray,
             gt_frames: int, fitted: int) -> dict:
    empty = errors.size == 0
    return {
        "mpjpe_mm": float(errors.mean()) if not empty else float("nan"),
        "rr_mpjpe_mm": float(rr_errors.mean()) if not empty else float("nan"),
        "pck150": float((errors <= PCK_THRESHOLD_MM).mean()) if not empty else 0.0,
        "flip_rate_arms": float(flips_arms.mean()) if flips_arms.size else 0.0,
        "flip_rate_legs": float(flips_legs.mean()) if flips_legs.size else 0.0,
        "coverage": fitted / gt_frames if gt_frames else 0.0,
        "gt_frames": int(gt_frames),
        "fitted_frames": int(fitted),
    }


def score(gt: JointsFile, result: JointsFile) -> dict:
    """Scores of ``result`` against ``gt``: overall (pooled over players and frames) and per player."""
    per_player = {}
    pooled = {"err": [], "rr": [], "arms": [], "legs": []}
    failures = []
    total_gt = total_fit = 0
    for pid, truth in gt.players.items():
        track = result.players.get(pid)
        gt_frames = truth.frames
        fitted_mask = np.isin(gt_frames, track.frames) if track is not None else np.zeros(len(gt_frames), bool)
        fitted = int(fitted_mask.sum())
        total_gt += len(gt_frames)
        total_fit += fitted
        if track is None or len(track.frames) == 0:
            failures.append(f"player {pid} missing from the result")
            per_player[pid] = {**_summary(np.empty(0), np.empty(0), np.empty(0), np.empty(0), len(gt_frames), 0), "missing": True}
            continue
        res = _filled(gt_frames, track.frames, track.positions)
        err = np.linalg.norm(res - truth.positions, axis=-1) * 1000.0
        rr = np.linalg.norm((res - res[:, _PELVIS:_PELVIS + 1]) - (truth.positions - truth.positions[:, _PELVIS:_PELVIS + 1]), axis=-1) * 1000.0
        arms = _flip_frames(truth.positions, res, FIT_SKELETON.arm_swap)
        legs = _flip_frames(truth.positions, res, FIT_SKELETON.leg_swap)
        per_player[pid] = {**_summary(err, rr, arms, legs, len(gt_frames), fitted), "missing": False}
        pooled["err"].append(err.ravel())
        pooled["rr"].append(rr.ravel())
        pooled["arms"].append(arms)
        pooled["legs"].append(legs)
    cat = {k: (np.concatenate(v) if v else np.empty(0)) for k, v in pooled.items()}
    overall = _summary(cat["err"], cat["rr"], cat["arms"], cat["legs"], total_gt, total_fit)
    return {**overall, "ok": not failures, "failures": failures, "players": per_player}
