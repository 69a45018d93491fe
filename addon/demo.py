"""`make demo`: the main job end to end on the embedded default capture.

What runs today: the default pose database is built when missing (about
three minutes on two cores; then reused), the default capture is read and checked, imported into a
Blender scene through the add-on's own operator (cameras with their exact
calibration, footage and masks as camera backgrounds, players), and saved as
``demo/demo.blend``; the calibration is written in the formats other tools read.
All stages (initial, consistency, optimisation) fit every player into
``demo/result.json`` and ``demo/report.md`` scores each stage against the
capture's truth, beside the single-frame baseline; ``demo/demo.blend`` holds the
cameras, footage, masks and one keyed armature per player, and
``demo/overlay_player<id>_<camera>.png`` shows the fitted skeleton over each camera's footage.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .core.calibration_io import write_calibration
from .core.capture import Capture
from .core.errors import SpacetimeError

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CAPTURE = REPO.parent / "shared" / "samples" / "s02_walk_3cam"


def run_demo(out: Path, capture_path: Path = DEFAULT_CAPTURE) -> int:
    if not (capture_path / "capture.json").is_file():
        raise SpacetimeError(f"the demo capture {capture_path} is missing (it comes with ../shared/samples)")
    out.mkdir(parents=True, exist_ok=True)
    capture = Capture.open(capture_path)
    seen = capture.validate()
    print(f"capture {capture.root.name}: {len(capture.cameras)} cameras, {len(capture.frames)} frames, "
          + ", ".join(f"player {p}: {n} camera-frames" for p, n in seen.items()))
    write_calibration(out / "calibration.toml", capture.cameras)
    write_calibration(out / "calibration.yml", capture.cameras)

    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="spacetime-blender-"))
    import bpy

    from . import blender as blender_layer

    from .blender.database_build import DEFAULT_CLIPS, BuildConfig, build_database, default_database_path
    from .cli import TextProgress

    bpy.ops.wm.read_factory_settings(use_empty=True)
    db_path = default_database_path()
    db = build_database(BuildConfig(clips=DEFAULT_CLIPS), db_path, progress=TextProgress(f"building {db_path.name}"))
    print(f"pose database {db_path}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views, "
          f"{len(db.clip_n_poses)} clips); contact sheet {db_path / 'contact_sheet.png'}")
    _estimate_and_report(capture_path, out, db_path)
    blender_layer.register()
    try:
        result = bpy.ops.spacetime.import_capture(directory=str(capture_path))
        if result != {"FINISHED"}:
            raise SpacetimeError("importing the demo capture into Blender failed")
        from .blender.estimate_ops import load_result

        players = load_result(bpy.context.scene, (out / "result.json").resolve())
        blend = (out / "demo.blend").resolve()
        bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
        print(f"wrote {blend} ({len([o for o in bpy.data.objects if o.type == 'CAMERA'])} cameras with footage and masks, "
              f"{len(players)} keyed player armature(s))")
    finally:
        blender_layer.unregister()
    print(f"wrote {out / 'calibration.toml'} and {out / 'calibration.yml'}")
    _overlays(capture, out)
    return 0


def _overlays(capture: Capture, out: Path) -> None:
    """One image per camera: the final skeleton over the footage of the middle fitted frame."""
    import cv2

    from .core import atomic
    from .core.joints import read_joints
    from .core.overlay import crop_around, draw_skeleton

    result = read_joints(out / "result.json")
    for pid, track in result.players.items():
        if not len(track.frames):
            continue
        i = len(track.frames) // 2
        frame = int(track.frames[i])
        for cam in capture.cameras:
            image = capture.read_footage(cam.name, frame)
            if image is None:
                continue
            drawn = draw_skeleton(image, cam, track.positions[i])
            crop = crop_around(drawn, cam.project(track.positions[i]))
            ok, data = cv2.imencode(".png", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
            atomic.write_bytes(out / f"overlay_player{pid}_{cam.name}.png", data.tobytes())
    print(f"wrote overlay images {out}/overlay_player*_<camera>.png (frame {frame})")


def _estimate_and_report(capture_path: Path, out: Path, db_path: Path) -> None:
    import time

    from .core import atomic
    from .core.initial import InitialSettings
    from .core.joints import read_joints
    from .core.metrics import score
    from .core.pipeline import run

    from .core.joints import JointsFile, PlayerTrack

    rows = []
    gt = read_joints(capture_path / "gt.json")
    started = time.perf_counter()
    single = run(capture_path, out / "result_single_frame.json", db_path, stages=("initial",),
                 settings=InitialSettings(window=1))
    n_frames = max(sum(len(t.frames) for t in single.players.values()), 1)
    rows.append(("single-frame lookup (Germann 2010)", score(gt, single), (time.perf_counter() - started) / n_frames))
    started = time.perf_counter()
    joints = run(capture_path, out / "result.json", db_path, stages=("initial", "consistency", "optimise"),
                 settings=InitialSettings(window=5))
    per_frame = (time.perf_counter() - started) / n_frames
    for stage, label in (("initial", "space-time initial (eq. 1, window 5)"), ("consistent", "+ consistency"),
                         ("final", "+ optimisation (eq. 4)")):
        stored = joints.extra["stages"][stage]
        tracks = JointsFile({pid: PlayerTrack(d["frames"], d["positions"]) for pid, d in stored.items()})
        rows.append((label, score(gt, tracks), per_frame if stage == "final" else None))
    lines = ["# Space-Time Pose demo", "", f"Capture `{capture_path.name}`, database `{db_path}`.", "",
             "| stage | MPJPE mm | root-relative mm | PCK@150 | flips arms | flips legs | coverage | s per player-frame |",
             "|---|---|---|---|---|---|---|---|"]
    for label, s, spf in rows:
        lines.append(f"| {label} | {s['mpjpe_mm']:.1f} | {s['rr_mpjpe_mm']:.1f} | {s['pck150']:.3f} | "
                     f"{s['flip_rate_arms']:.3f} | {s['flip_rate_legs']:.3f} | {s['coverage']:.2f} | "
                     f"{'-' if spf is None else f'{spf:.3f}'} |")
    lines += ["", "Seconds per player-frame include reading the masks; the last one covers all three stages.", ""]
    atomic.write_text(out / "report.md", "\n".join(lines))
    print("\n".join(lines[4:4 + 2 + len(rows)]))
    print(f"wrote {out / 'result.json'} and {out / 'report.md'}")
