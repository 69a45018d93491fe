"""Benchmark: where the fit's movement under a one-pixel mask change comes from (issue 22, item 3).

    .venv/bin/python -m bench.stability_causes --database DB [CAPTURE ...]

``bench.bench_stability`` measures how far a 1-px erosion or dilation of every mask moves each stage. This takes the
movement of the final fit apart, per capture (default: the development set's s09_run_3cam_exact and
s02_walk_3cam; the database must hold out their motion, e.g. bench/out/dev_heldout.stpdb):

- the initial stage on an *opened* copy (eroded, then dilated back: the silhouette less its sub-pixel details),
  against the original: how much a near-invisible change reshuffles eq. 1's database choices;
- the final fit on the eroded and on the dilated copy, from its own start (what the pipeline does), then with the
  unperturbed run's girth, bone lengths or both held, then from the unperturbed run's consistent start (so the
  start is the same and only the masks differ), then from that start with eq. 5 or eq. 6 alone, with a 1-2 px
  dead zone on eq. 5's distances (a "soft" silhouette distance) and with a 4x prior (w_DB 0.2);
- each variant's pelvis-relative error against the truth, so that a stabler fit is not bought with accuracy.

Writes bench/out/stability_causes.md and .json.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

DEFAULT_CAPTURES = ("s09_run_3cam_exact", "s02_walk_3cam")


def opened_copy(truth, target: Path) -> None:
    """A copy of a capture whose silhouettes are eroded by one pixel and dilated back (a morphological opening)."""
    import cv2

    from addon.core.capture.format import Capture

    shutil.copytree(truth.root, target, ignore=shutil.ignore_patterns("masks"))
    copy = Capture.open(target, check=False)
    kernel = np.ones((3, 3), np.uint8)
    for cam in truth.camera_names:
        (target / "masks" / cam).mkdir(parents=True)
        for f in truth.frames:
            labels = truth.read_mask(cam, f)
            out = np.zeros_like(labels)
            for p in truth.players:
                opened = cv2.dilate(cv2.erode((labels == p.id).astype(np.uint8), kernel), kernel) > 0
                out[opened & (labels == p.id)] = p.id  # an opening stays inside the original silhouette
            copy.write_mask(cam, f, out)


class dead_zone:
    """Within the block, eq. 5's distances lose ``pixels`` (a point that close outside the silhouette is free)."""

    def __init__(self, pixels: float):
        self.pixels = pixels

    def __enter__(self):
        from addon.core.estimate import optimise as module

        self.module, self.original = module, module.view_from_crop

        def softened(*args, **kwargs):
            view = self.original(*args, **kwargs)
            view.dt = np.maximum(view.dt - self.pixels, 0.0).astype(np.float32)
            return view

        module.view_from_crop = softened
        return self

    def __exit__(self, *exc):
        self.module.view_from_crop = self.original


def main(argv=None) -> int:
    from addon.core.capture.format import Capture
    from addon.core.database.format import PoseDatabase
    from addon.core.estimate.matching import Matcher
    from addon.core.estimate.pipeline import estimate, run_optimise
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score
    from bench import devset
    from bench.bench_prepare import fit_distance, perturbed_copy

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("captures", nargs="*", type=Path)
    parser.add_argument("--database", type=Path, required=True)
    parser.add_argument("--work", type=Path, default=REPO / "bench" / "out" / "stability_causes")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "stability_causes.md")
    args = parser.parse_args(argv)
    captures = args.captures or devset.available(DEFAULT_CAPTURES)
    if not captures:
        print("error: no captures (the development set is not beside this checkout): name some", file=sys.stderr)
        return 2
    db = PoseDatabase.load(args.database)
    matcher = Matcher(db)
    rows = []
    started = time.perf_counter()
    for path in captures:
        truth = Capture.open(path)
        gt = read_joints(path / "gt.json")
        ids = [int(p) for p in gt.players]
        settings = EstimateSettings(players=ids)

        def rr(fit: dict) -> float:  # {player: OptimiseResult or stage result}
            return score(gt, JointsFile({str(p): PlayerTrack(r.frames, r.positions) for p, r in fit.items()}))[
                "rr_mpjpe_mm"]

        def moved(a: dict, b: dict) -> float:
            return float(np.mean([fit_distance(a[str(p)], b[str(p)])[0] for p in ids]))

        original = estimate(truth, db, settings, matcher=matcher)
        base = {str(p): original[str(p)]["optimise"] for p in ids}

        def row(perturbation: str, variant: str, fit: dict, reference: dict | None = None):
            """``fit`` on the perturbed masks against ``reference``, the same variant on the capture's own masks
            (by default the pipeline's unperturbed final fit)."""
            reference = reference or base
            rows.append({"capture": path.name, "perturbation": perturbation, "variant": variant,
                         "moved_rr_mm": moved(reference, fit), "rr_mm": rr(fit), "rr_reference_mm": rr(reference)})
            print(f"{path.name} {perturbation} {variant}: moved {rows[-1]['moved_rr_mm']:.1f} mm, "
                  f"RR {rows[-1]['rr_mm']:.1f} (unperturbed {rows[-1]['rr_reference_mm']:.1f})", file=sys.stderr,
                  flush=True)

        row("none", "pipeline on the capture's own masks (the reference)", base)
        target = args.work / f"{path.name}-opened"
        shutil.rmtree(target, ignore_errors=True)
        opened_copy(truth, target)
        fit = estimate(Capture.open(target), db, replace(settings, stages=("initial",)), matcher=matcher)
        row("opened", "initial stage", {p: r["initial"] for p, r in fit.items()},
            {p: r["initial"] for p, r in original.items()})
        shutil.rmtree(target)
        for how in ("erode", "dilate"):
            target = args.work / f"{path.name}-{how}"
            shutil.rmtree(target, ignore_errors=True)
            perturbed_copy(truth, target, how)
            copy = Capture.open(target)
            own = estimate(copy, db, settings, matcher=matcher)
            row(how, "pipeline (own start, girth, lengths)", {p: r["optimise"] for p, r in own.items()})

            def refit(start: dict, run_settings=settings, lengths: bool = False, capture=copy) -> dict:
                return {str(p): run_optimise(capture, db, p, start[str(p)]["initial"],
                                             start[str(p)]["consistency"].positions, run_settings,
                                             lengths=base[str(p)].lengths if lengths else None) for p in ids}

            def changed_energy(variant: str, run_settings) -> None:
                """A changed eq. 4 from the unperturbed start, against itself on the capture's own masks."""
                row(how, variant, refit(original, run_settings), refit(original, run_settings, capture=truth))

            girth = replace(settings, body_width=float(np.mean([base[str(p)].body_width for p in ids])))
            row(how, "own start, unperturbed girth", refit(own, girth))
            row(how, "own start, unperturbed lengths", refit(own, lengths=True))
            row(how, "own start, unperturbed girth and lengths", refit(own, girth, lengths=True))
            row(how, "unperturbed start", refit(original))
            row(how, "unperturbed start, girth and lengths", refit(original, girth, lengths=True))
            row(how, "unperturbed start, same settings refitted", refit(original), refit(original, capture=truth))
            changed_energy("unperturbed start, eq. 5 alone (w_f 0)", replace(settings, w_f=0.0))
            changed_energy("unperturbed start, eq. 6 alone (w_s 0)", replace(settings, w_s=0.0))
            for pixels in (1.0, 2.0):
                with dead_zone(pixels):
                    changed_energy(f"unperturbed start, eq. 5 dead zone {pixels:g} px", settings)
            changed_energy("unperturbed start, prior x4 (w_DB 0.2)", replace(settings, w_db=0.2))
            changed_energy("unperturbed start, prior /2 (w_DB 0.025)", replace(settings, w_db=0.025))
            shutil.rmtree(target)
    seconds = time.perf_counter() - started
    lines = ["# Where the fit's movement under a 1-px mask change comes from", "",
             f"Database `{args.database}` ({db.n_entries} entries); command `python -m bench.stability_causes "
             f"--database {args.database} {' '.join(str(c) for c in args.captures)}`; {seconds:.0f} s.", "",
             "Moved: mean pelvis-relative joint distance (mm) between the variant's fit on the perturbed masks and "
             "its reference on the capture's own masks: the pipeline's final fit, or for a changed eq. 4 the same "
             "change from the same start (the \"opened\" row: initial stage against initial stage). RR: "
             "pelvis-relative MPJPE against the truth (mm) of the perturbed fit and of the reference. "
             "\"Unperturbed\" names what was taken from the run on the capture's own masks.", "",
             "| capture | perturbation | variant | moved mm | RR mm perturbed / reference |", "|---|---|---|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['capture']} | {r['perturbation']} | {r['variant']} | {r['moved_rr_mm']:.1f} | "
                     f"{r['rr_mm']:.1f} / {r['rr_reference_mm']:.1f} |")
    from addon.core import atomic

    atomic.write_text(args.out, "\n".join(lines) + "\n")
    atomic.write_text(args.out.with_suffix(".json"), json.dumps(rows, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
