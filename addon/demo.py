"""`make demo`: the main job end to end on the embedded default capture.

What runs: the demo's pose database is built when missing (:data:`DEMO_CLIPS`, the locomotion around the demo's
walks, never the motion the demo scores: subject 2 and 07_04, so that the demo measures new motion, not a lookup of
its own; two to three minutes on two cores the first time, then reused), the embedded default capture (two
players, three cameras, generated once into ``demo/capture``) is read and checked, imported into a
Blender scene through the add-on's own operator (cameras with their exact
calibration, footage and masks as camera backgrounds, players), and saved as
``demo/demo.blend``; the calibration is written in the formats other tools read.
All stages (initial, consistency, optimisation) fit every player into
``demo/result.json`` and ``demo/report.md`` scores each stage against the
capture's truth, beside the single-frame baseline (and so is the shared
independent sample capture, where ../shared is there); ``demo/demo.blend`` holds the
cameras, footage, masks and one keyed armature per player, and
``demo/overlay_player<id>_<camera>.png`` shows the fitted skeleton over each camera's footage.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from .core.capture.calibration import write_calibration
from .core.capture.format import Capture

REPO = Path(__file__).resolve().parent.parent
SHARED_SAMPLE = REPO.parent / "shared" / "samples" / "s02_walk_3cam"  # the independent sample, beside a CI checkout
# the motion the demo scores (its capture's two clips, and the independent sample's subject), held out of its database
DEMO_HELD_OUT = ("02_*", "07_04")
# The demo database's clips: what a walking or jogging player does and the motion around it, from other subjects
# (and subject 7's other clips), so that the demo's two walks (02_01, 07_04) and the sample's (02_01) are new to it.
# A first `make demo` has to finish within minutes on two cores (issue 23): these 35 of the 92 shipped clips render
# 4,501 poses from the default 32 views (285,600 entries) in 80-110 s on two cores, where every clip but the held-out
# ones renders 17,469 (1,113,312 entries) in 310 s, and both score the demo's captures alike (final MPJPE /
# root-relative when chosen: demo capture 48.1 / 36.6 mm against 48.5 / 37.5, shared walk sample 93.2 / 37.5 against
# 97.5 / 42.5).
# Left out: playground climbing (01_*), dance (05_02+), jumps (13_*, 14_*), martial arts, the dribbles in place and
# the shots (06_13-06_15).
DEMO_CLIPS = (
    "05_01", "06_01", "07_01", "08_01",  # walks of four subjects
    "07_12",  # a brisk walk (subject 7's slow walk, 07_04, is player 2's motion: held out)
    "08_07",  # a walk with an exaggerated stride
    "03_01", "03_02", "03_03", "03_04",  # walks on uneven terrain: short and long strides, steps up and down
    "09_12",  # walking forward, backward and sideways
    "09_01", "09_02", "09_03", "09_04", "09_05", "09_06", "09_07", "09_08", "09_09", "09_10", "09_11",  # runs
    "06_02", "06_03", "06_04", "06_05",  # basketball dribbles forward: a jog leaning forward, an arm held out
    "06_06", "06_07", "06_08", "06_09",  # ... backward, and sideways
    "06_10", "06_11", "06_12",  # ... with 90-degree turns left and right
    "10_01", "10_03",  # soccer kicks: a footballer's swing of the leg between strides
)


def demo_clips() -> list[str]:
    """The demo database's clip paths (:data:`DEMO_CLIPS` among the shipped clips, in their order); none held out."""
    import fnmatch

    from .core.database.build_plan import DEFAULT_CLIPS

    clips = [c for c in DEFAULT_CLIPS if Path(c).stem in DEMO_CLIPS]
    missing = sorted(set(DEMO_CLIPS) - {Path(c).stem for c in clips})
    held = [c for c in clips if any(fnmatch.fnmatch(Path(c).stem, pat) for pat in DEMO_HELD_OUT)]
    if missing or held:  # a renamed clip, or the demo's own motion in its database: the demo would mislead
        raise RuntimeError(f"demo clips missing: {missing}; held-out motion in the demo's database: {held}")
    return clips


def demo_database_path() -> Path:
    from .core.database.format import DEFAULT_DATABASE

    return DEFAULT_DATABASE.with_name("demo.stpdb")


def demo_capture(out: Path) -> Path:
    """The embedded default: two players (a walk crossing a slow walk), three broadcast cameras, loose calibration,
    generated once with the add-on's capture synthesiser (:mod:`.synthesis`) and kept in ``out/capture``."""
    path = out / "capture"
    if (path / "capture.json").is_file():
        return path
    from .core.progress import TextProgress
    from .synthesis import CaptureSpec, PlayerSpec, generate_capture

    players = [PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=20.0),
               PlayerSpec(2, "data/mocap/cmu_mb/07_04.bvh", start_xy=(-10.0, -19.0), heading_deg=160.0,
                          shirt=(0.8, 0.15, 0.1), shorts=(0.95, 0.95, 0.95))]
    spec = CaptureSpec(players, n_frames=60, n_cameras=3, seed=2, calibration_noise=True, mask_noise=True)
    return generate_capture(spec, path, progress=TextProgress("rendering the demo capture"))


def run_demo(out: Path, capture_path: Path | None = None) -> int:
    out = Path(out).resolve()  # the .blend keeps paths relative to itself: they must start absolute
    out.mkdir(parents=True, exist_ok=True)
    db_path = demo_database_path()
    if not (db_path / "header.json").is_file() or not (out / "capture" / "capture.json").is_file():
        print(f"First run: rendering the demo capture (about half a minute) and building the demo's pose database from "
              f"{len(DEMO_CLIPS)} locomotion clips, none of the demo's own motion (two to three minutes on two cores): "
              f"three to five minutes in all; later runs reuse both and take about one.")
    capture_path = Path(capture_path).resolve() if capture_path else demo_capture(out)
    capture = Capture.open(capture_path)
    seen = capture.validate()
    print(f"capture {capture.root.name}: {len(capture.cameras)} cameras, {len(capture.frames)} frames, "
          + ", ".join(f"player {p}: {n} camera-frames" for p, n in seen.items()))
    write_calibration(out / "calibration.toml", capture.cameras)
    write_calibration(out / "calibration.yml", capture.cameras)
    footage_lines = _prepare_from_footage(capture, out)

    from .blender_env import import_bpy

    bpy = import_bpy()

    from .blender.database_build import build_database
    from .core.database.build_plan import DEFAULT_CLIPS, BuildConfig
    from .core.progress import TextProgress

    bpy.ops.wm.read_factory_settings(use_empty=True)
    clips = demo_clips()
    config = BuildConfig(clips=clips)
    db = build_database(config, db_path, progress=TextProgress(f"building {db_path.name}"), jobs=os.cpu_count() or 1)
    print(f"pose database {db_path}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views, "
          f"{len(db.header.get('clips', []))} clips); contact sheet {db_path / 'contact_sheet.png'}")
    held = (f"Database `{db_path}`: {len(clips)} of the {len(DEFAULT_CLIPS)} shipped clips, the locomotion around the "
            f"demo's walks (walks, a brisk walk, walks on uneven terrain, walking backward and sideways, runs, "
            f"basketball dribbles forward, backward, sideways and turning, two kicks: "
            f"{', '.join(sorted(Path(c).stem for c in clips))}); {db.n_entries:,} entries ({db.n_poses} poses x {db.n_views} "
            f"views: {config.azimuths} azimuths x {len(config.elevations)} elevations, "
            f"{' and '.join(f'{e:g}' for e in config.elevations)} degrees). Held out: {', '.join(DEMO_HELD_OUT)} "
            f"(all of subject 2, whose walk 02_01 is player 1 and the independent sample, and 07_04, player 2's slow "
            f"walk), so everything the demo scores is motion new to its database.")
    lines = [held, ""] + footage_lines + _estimate_and_report(capture_path, out, db_path, "result.json")
    if SHARED_SAMPLE.is_dir() and SHARED_SAMPLE != capture_path:  # the independent check, where shared/ is beside
        lines += _estimate_and_report(SHARED_SAMPLE, out, db_path, "result_sample.json")
    from .core import atomic

    atomic.write_text(out / "report.md", "\n".join(["# Space-Time Pose demo", ""] + lines))
    print(f"wrote {out / 'result.json'} and {out / 'report.md'}")
    from .blender_env import import_blender_layer
    from .core.results.joints import read_joints

    write_blend = import_blender_layer("blend_file").write_blend
    blend = write_blend(capture_path, out / "result.json", (out / "demo.blend").resolve())
    print(f"wrote {blend} ({len(capture.cameras)} cameras with footage and masks, "
          f"{len(read_joints(out / 'result.json').players)} keyed player armature(s))")
    print(f"wrote {out / 'calibration.toml'} and {out / 'calibration.yml'}")
    _overlays(capture, out)
    return 0


def _prepare_from_footage(capture: Capture, out: Path) -> list[str]:
    """The front end on the demo's footage alone: masks and identities as `addon.cli prepare` makes them, compared
    with the masks the capture was rendered with. Report lines."""
    import shutil

    from .core.capture.prepare import PrepareSettings, mask_agreement, prepare
    from .core.progress import TextProgress

    videos = {c: capture.root / "footage" / f"{c}.mp4" for c in capture.camera_names}
    if not all(p.is_file() for p in videos.values()):
        return []
    target = out / "from_footage"
    if (target / "capture.json").is_file():  # this demo's own output of an earlier run
        shutil.rmtree(target)
    started = time.perf_counter()
    prepare(videos, capture.cameras, target, PrepareSettings(frame_start=capture.frame_start),
            progress=TextProgress("preparing masks from the footage"))
    seconds = time.perf_counter() - started
    agreement = mask_agreement(capture, Capture.open(target))
    line = (f"From the footage alone (`addon.cli prepare`, {seconds:.0f} s): {agreement['players_found']} players "
            f"(the capture has {agreement['players_true']}), {agreement['swaps']} identity swaps, mean IoU "
            f"{agreement['iou_mean']:.3f} with the rendered masks (merged silhouettes are labelled unknown, so they "
            f"count 0); capture in `{target}`.")
    print(line)
    return [line, ""]


def _overlays(capture: Capture, out: Path) -> None:
    """One image per camera: the final skeleton over the footage of the middle fitted frame."""
    import cv2

    from .core import atomic
    from .core.results.joints import read_joints
    from .core.results.overlay import crop_around, draw_skeleton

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


def _estimate_and_report(capture_path: Path, out: Path, db_path: Path, result_name: str) -> list[str]:
    from .core.results.joints import read_joints
    from .core.results.metrics import score
    from .core.estimate.pipeline import run
    from .core.estimate.settings import EstimateSettings

    from .core.results.joints import JointsFile, PlayerTrack

    rows = []
    gt = read_joints(capture_path / "gt.json")
    started = time.perf_counter()
    single = run(capture_path, out / result_name.replace(".json", "_single_frame.json"), db_path,
                 EstimateSettings(stages=("initial",), window=1))
    n_frames = max(sum(len(t.frames) for t in single.players.values()), 1)
    rows.append(("single-frame lookup (Germann 2010)", score(gt, single), (time.perf_counter() - started) / n_frames))
    started = time.perf_counter()
    joints = run(capture_path, out / result_name, db_path, EstimateSettings(window=5))
    per_frame = (time.perf_counter() - started) / n_frames
    for stage, label in (("initial", "space-time initial (eq. 1, window 5)"), ("consistent", "+ consistency"),
                         ("final", "+ optimisation (eq. 4)")):
        stored = joints.extra["stages"][stage]
        tracks = JointsFile({pid: PlayerTrack(d["frames"], d["positions"]) for pid, d in stored.items()})
        rows.append((label, score(gt, tracks), per_frame if stage == "final" else None))
    n_players = len(gt.players)
    lines = [f"## Capture `{capture_path}` ({n_players} player(s))", "", f"Database `{db_path}`; result `{result_name}`.", "",
             "| stage | MPJPE mm | root-relative mm | PCK@150 | flips arms | flips legs | coverage | s per player-frame |",
             "|---|---|---|---|---|---|---|---|"]
    for label, s, spf in rows:
        lines.append(f"| {label} | {s['mpjpe_mm']:.1f} | {s['rr_mpjpe_mm']:.1f} | {s['pck150']:.3f} | "
                     f"{s['flip_rate_arms']:.3f} | {s['flip_rate_legs']:.3f} | {s['coverage']:.2f} | "
                     f"{'-' if spf is None else f'{spf:.3f}'} |")
    lines += ["", "Seconds per player-frame include reading the masks; the last one covers all three stages.", ""]
    print("\n".join(lines))
    return lines
