"""Weight sets of eq. 2 and eq. 4, and their automatic tuning against annotated 2D joints (paper, section VI).

A weight set (``weights.json``)::

    {"format": "spacetime-weights/1",
     "consistency": {"t": 1.0, "db": 0.5, "motion": 1.0, "heading": 0.5, "flow": 1.0},
     "optimise": {"w_s": 9.0, "w_f": 15.0, "w_db": 0.025, "w_rot": 2.0, "w_p": 1.0, "w_l": 20.0},
     "tuned": {...how it was made: captures, objective, cross-validation...}}

``consistency`` are :class:`~addon.core.estimate.consistency.ConsistencyWeights` (dimensionless, each term divided by a
typical size), ``optimise`` the weights of eq. 4 (:class:`~addon.core.estimate.optimise.OptimiseSettings`). "default" is
the shipped set; "paper" is Table I (eq. 4 on the paper's own terms, eq. 2's lambda_DB = 0.15 and lambda_t = 0.3
on the raw E_DB and E_t). Both, and every weight's range, are those of
:class:`~addon.core.estimate.settings.EstimateSettings`.

Annotated 2D joints (``joints2d.json``, in a capture folder or given with ``--annotations``)::

    {"format": "spacetime-joints2d/1",
     "joints": ["pelvis", "thorax", ...],          the 15 joints of capture-format.md, in this order
     "players": {"1": {"cam_left": {"frames": [1, 5, 9],
                                    "points": [[[x, y] or null, ... one per joint], ... one per frame]}}}}

Pixels follow the capture's convention (OpenCV: the centre of the top-left pixel is (0, 0)); ``null`` is a joint
that was not clicked (hidden, or not sure). A capture with ``gt.json`` needs no file: its truth is projected
through ``truth_cameras.json`` when there is one (what clicks on the footage would give), else through the
capture's cameras.

The tuning objective is the mean distance between the fit's joints, projected through the capture's cameras with
the fitted camera shifts, and the annotated ones, in percent of the player's annotated height in that image.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import atomic
from ..errors import SpacetimeError
from ..skeleton import FIT_JOINTS
from .settings import EstimateSettings, weight_spec

WEIGHTS_FORMAT = "spacetime-weights/1"
JOINTS2D_FORMAT = "spacetime-joints2d/1"


@dataclass
class Weights:
    consistency: dict = field(default_factory=dict)
    optimise: dict = field(default_factory=dict)
    tuned: dict = field(default_factory=dict)

    def settings(self, base: EstimateSettings | None = None) -> EstimateSettings:
        """``base`` (default: the shipped settings) with these weights."""
        return (base or EstimateSettings()).with_weights(self)

    def to_dict(self) -> dict:
        out = {"format": WEIGHTS_FORMAT, "consistency": self.consistency, "optimise": self.optimise}
        if self.tuned:
            out["tuned"] = self.tuned
        return out


def weights_of(settings: EstimateSettings) -> Weights:
    """The weight set of some settings."""
    return Weights(settings.weights("consistency"), settings.weights("optimise"))


def default_weights() -> Weights:
    return weights_of(EstimateSettings())


def paper_weights() -> Weights:
    """Table I: eq. 4's weights, and eq. 2's lambda_DB = 0.15, lambda_t = 0.3 on the raw E_DB and E_t."""
    return weights_of(EstimateSettings.paper())


def load_weights(spec: str | Path) -> Weights:
    """"default", "paper" or the path of a weights.json (validated: every weight in its range)."""
    if str(spec) == "default":
        return default_weights()
    if str(spec) == "paper":
        return paper_weights()
    path = Path(spec)
    if not path.is_file():
        raise SpacetimeError(f"no weight set at {path}: give default, paper or a weights.json written by `tune`")
    data = atomic.read_json(path, SpacetimeError, problem="is not a weight set")
    if not isinstance(data, dict) or data.get("format") != WEIGHTS_FORMAT:
        raise SpacetimeError(f"{path} is not a weight set (format {data.get('format') if isinstance(data, dict) else None!r}, "
                             f"expected {WEIGHTS_FORMAT!r})")
    base = default_weights()
    out = Weights(dict(base.consistency), dict(base.optimise), data.get("tuned") or {})
    for part in ("consistency", "optimise"):
        given = data.get(part, {})
        if not isinstance(given, dict):
            raise SpacetimeError(f"{path}: '{part}' must be an object of weights")
        unknown = [k for k in given if weight_spec(part, k) is None]
        if unknown:
            raise SpacetimeError(f"{path}: unknown {part} weight(s) {', '.join(sorted(unknown))} "
                                 f"(known: {', '.join(getattr(base, part))})")
        for k, v in given.items():
            problem = weight_spec(part, k).problem(v)
            if problem is not None:
                raise SpacetimeError(f"{path}: {part} weight {k} {problem}")
            getattr(out, part)[k] = float(v)
    return out


def save_weights(path: str | Path, weights: Weights) -> None:
    atomic.write_text(Path(path), json.dumps(weights.to_dict(), indent=1) + "\n")


# --------------------------------------------------------------------------- #
# Annotated 2D joints
# --------------------------------------------------------------------------- #
def read_annotations(path: str | Path, camera_names: list[str]) -> dict:
    """{player: {camera: (frames (N,), points (N, 15, 2) with NaN where not clicked)}} from a joints2d.json."""
    path = Path(path)
    data = atomic.read_json(path, SpacetimeError, problem="is not a file of annotated 2D joints")
    if not isinstance(data, dict) or data.get("format") != JOINTS2D_FORMAT:
        raise SpacetimeError(f"{path} is not a file of annotated 2D joints (expected format {JOINTS2D_FORMAT!r})")
    if list(data.get("joints", [])) != list(FIT_JOINTS):
        raise SpacetimeError(f"{path}: 'joints' must list the 15 joints of the capture format in order")
    out = {}
    for pid, cams in (data.get("players") or {}).items():
        if not isinstance(cams, dict):
            raise SpacetimeError(f"{path}: player {pid} must map camera names to annotations")
        out[str(pid)] = {}
        for cam, ann in cams.items():
            if cam not in camera_names:
                raise SpacetimeError(f"{path}: player {pid}: no camera {cam!r} in the capture ({', '.join(camera_names)})")
            try:
                frames = np.asarray(ann["frames"], dtype=np.int64)
                points = np.array([[[np.nan, np.nan] if p is None else p for p in row] for row in ann["points"]],
                                  dtype=np.float64)
            except (KeyError, TypeError, ValueError) as exc:
                raise SpacetimeError(f"{path}: player {pid}, camera {cam}: frames and points are malformed ({exc})") from None
            if points.shape != (len(frames), len(FIT_JOINTS), 2):
                raise SpacetimeError(f"{path}: player {pid}, camera {cam}: {len(frames)} frames need "
                                     f"{len(frames)} x {len(FIT_JOINTS)} points of [x, y] or null")
            out[str(pid)][cam] = (frames, points)
    return out


def annotations_of(capture, annotations: Path | None = None) -> dict:
    """The capture's annotated 2D joints: the given file, its joints2d.json, or its truth projected."""
    from ..capture.camera import Camera
    from ..results.joints import read_joints

    root = Path(capture.root)
    for path in (annotations, root / "joints2d.json"):
        if path is not None and Path(path).is_file():
            return read_annotations(path, capture.camera_names)
    if not (root / "gt.json").is_file():
        raise SpacetimeError(f"{root} has neither annotated 2D joints (joints2d.json) nor a truth (gt.json) to tune on")
    cams = {c.name: c for c in capture.cameras}
    truth = root / "truth_cameras.json"
    if truth.is_file():
        for c in json.loads(truth.read_text()).get("cameras", []):
            if c.get("name") in cams:
                cams[c["name"]] = Camera.from_dict({k: c[k] for k in ("name", "width", "height", "K", "dist", "R", "t")})
    gt = read_joints(root / "gt.json")
    return {pid: {name: (track.frames, cam.project(track.positions)) for name, cam in cams.items()}
            for pid, track in gt.players.items()}


def projection_error(capture, frames: np.ndarray, positions: np.ndarray, shifts: np.ndarray, annotations: dict) -> float:
    """Mean 2D joint error (% of the annotated player's height in each image) of one player's fit; ``shifts``
    (F, C, 2) are the fit's camera shifts, ``annotations`` {camera: (frames, points)}."""
    errors = []
    for c, cam in enumerate(capture.cameras):
        if cam.name not in annotations:
            continue
        ann_frames, points = annotations[cam.name]
        common, ia, ib = np.intersect1d(frames, ann_frames, return_indices=True)
        if not len(common):
            continue
        uv = cam.project(positions[ia]) + shifts[ia, c][:, None, :]
        target = points[ib]
        height = np.nanmax(target[..., 1], axis=1) - np.nanmin(target[..., 1], axis=1)
        d = np.linalg.norm(uv - target, axis=-1) / np.maximum(height, 1.0)[:, None]
        errors.append(d[np.isfinite(d)])
    if not errors or not sum(len(e) for e in errors):
        return float("nan")
    return float(np.concatenate(errors).mean() * 100.0)


# --------------------------------------------------------------------------- #
# Tuning
# --------------------------------------------------------------------------- #
class _Case:
    """One capture's fixed part of the pipeline (the initial stage, the views) and its annotations."""

    def __init__(self, capture_path: Path, db, settings: EstimateSettings, matcher, prior,
                 annotations: Path | None = None):
        from ..capture.format import Capture
        from .initial import observe
        from .optimise import prepare_views
        from .pipeline import run_initial

        self.capture = Capture.open(capture_path)
        self.annotations = annotations_of(self.capture, annotations)
        ids = [int(p) for p in self.annotations]
        obs = observe(self.capture, ids)
        self.players = {}
        for pid in ids:
            init = run_initial(self.capture, db, pid, settings, obs, matcher, prior)
            if len(init.frames) == 0:
                continue
            views = prepare_views(self.capture, pid, init.frames, init.entries >= 0, settings.cell_stride, obs)
            self.players[str(pid)] = (init, views)
        self.settings = settings
        self.prior = prior
        self.db = db

    def evaluate(self, weights: Weights) -> float:
        """The objective of the later stages with these weights. Eq. 2 runs on E_t, E_DB and the motion alone
        (no footage, no template): what a weight changes, not what the images add, is measured."""
        from .consistency import make_consistent
        from .optimise import optimise
        from .pipeline import chosen_errors, chosen_shifts

        settings = weights.settings(self.settings)
        errs = []
        for pid, (init, views) in self.players.items():
            cons = make_consistent(init.frames, init.positions, init.error, self.capture.cameras, init.shifts,
                                   init.entries >= 0, None, self.prior, candidates=init.candidates,
                                   candidate_error=init.candidate_error, weights=settings.consistency_weights(),
                                   fps=self.capture.fps, candidate_prior=init.candidate_prior)
            fit = optimise(init.frames, cons.positions, chosen_shifts(init, cons), views,
                           np.asarray(self.db.pose_swing)[:, 1:], settings.optimise_settings(),
                           errors=chosen_errors(init, cons), fps=self.capture.fps)
            errs.append(projection_error(self.capture, fit.frames, fit.positions, fit.shifts, self.annotations[pid]))
        return float(np.nanmean(errs)) if errs else float("nan")


def _objective(cases: list[_Case], weights: Weights) -> float:
    return float(np.mean([case.evaluate(weights) for case in cases]))


def search(cases: list[_Case], start: Weights, budget: int = 40, log=print, keys=None) -> tuple[Weights, float, list]:
    """Coordinate search in log space: each weight doubled and halved in turn, kept where the objective drops;
    the step shrinks to sqrt(2) once a round changes nothing. ``budget`` objective evaluations at most."""
    # the flow weight is left alone: it acts only with the flow evidence, which the objective does not use
    keys = keys or [("consistency", k) for k in start.consistency if k != "flow"] + [("optimise", k) for k in start.optimise]
    best = Weights(dict(start.consistency), dict(start.optimise))
    best_value = _objective(cases, best)
    history = [(dict(best.consistency), dict(best.optimise), best_value)]
    log(f"start: {best_value:.3f} %")
    used = 1
    for factor in (2.0, 2.0 ** 0.5):
        improved = True
        while improved and used < budget:
            improved = False
            for part, key in keys:
                for f in (factor, 1.0 / factor):
                    if used >= budget:
                        break
                    trial = Weights(dict(best.consistency), dict(best.optimise))
                    getattr(trial, part)[key] = getattr(best, part)[key] * f
                    value = _objective(cases, trial)
                    used += 1
                    history.append((dict(trial.consistency), dict(trial.optimise), value))
                    if value < best_value - 1e-4:
                        best, best_value, improved = trial, value, True
                        log(f"{part}.{key} x{f:.2f}: {value:.3f} %")
                        break
    return best, best_value, history


def tune(capture_paths: list[Path], db, settings: EstimateSettings | None = None, folds: int = 0, budget: int = 40,
         annotations: dict | None = None, log=print) -> Weights:
    """Tune eq. 2's and eq. 4's weights on the captures, starting from those of ``settings`` (which also give the
    initial stage and the optimisation's schedule); with ``folds`` > 1 also cross-validate: tune on the other
    folds, score the held-out one, and report both. The returned set is tuned on every capture."""
    from .consistency import PosePrior
    from .matching import Matcher

    if not capture_paths:
        raise SpacetimeError("tune needs at least one capture with annotated 2D joints or a truth")
    settings = (settings or EstimateSettings()).validate()
    started = time.perf_counter()
    matcher, prior = Matcher(db), PosePrior.from_database(db)
    cases = {}
    for path in capture_paths:
        log(f"{Path(path).name}: initial stage")
        cases[Path(path).name] = _Case(Path(path), db, settings, matcher, prior,
                                       (annotations or {}).get(Path(path).name))
    start = weights_of(settings)
    cross = []
    names = sorted(cases)
    if folds > 1:
        if folds > len(names):
            raise SpacetimeError(f"{folds} folds need at least {folds} captures, got {len(names)}")
        for k in range(folds):
            held = names[k::folds]
            train = [cases[n] for n in names if n not in held]
            tuned, train_value, _ = search(train, start, budget, log=lambda line, k=k: log(f"fold {k + 1}: {line}"))
            before = {n: cases[n].evaluate(start) for n in held}
            after = {n: cases[n].evaluate(tuned) for n in held}
            cross.append({"held_out": held, "train_objective": round(train_value, 4),
                          "held_out_before": {n: round(v, 4) for n, v in before.items()},
                          "held_out_after": {n: round(v, 4) for n, v in after.items()}})
            log(f"fold {k + 1}: held out {', '.join(held)}: {np.mean(list(before.values())):.3f} % -> "
                f"{np.mean(list(after.values())):.3f} %")
    best, value, history = search(list(cases.values()), start, budget, log=log)
    best.tuned = {"captures": names, "objective_percent_of_height": round(value, 4),
                  "start_objective": round(history[0][2], 4), "evaluations": len(history), "cross_validation": cross,
                  "database": str(getattr(db, "path", "")), "seconds": round(time.perf_counter() - started, 1),
                  "date": time.strftime("%Y-%m-%d")}
    return best
