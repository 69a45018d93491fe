"""Headless command line of Space-Time Pose.

    .venv/bin/python -m addon.cli prepare --video cam_a=a.mp4 --video cam_b=b.mp4 --calibration cams.toml --out CAPTURE
    .venv/bin/python -m addon.cli check CAPTURE [--deep]
    .venv/bin/python -m addon.cli score GT.json RESULT.json [--json]
    .venv/bin/python -m addon.cli calibration IN OUT      (.toml / .yml / .xml / capture.json)
    .venv/bin/python -m addon.cli estimate CAPTURE --out RESULT.json [--database DB] [--players 1,2] [--window 5]
    .venv/bin/python -m addon.cli estimate CAPTURE --out RESULT.json --blend OUT.blend
    .venv/bin/python -m addon.cli export RESULT.json --format bvh|bvh-mixamo|fbx|glb --out DIR
    .venv/bin/python -m addon.cli retarget RESULT.json --target RIG.blend --armature rig --player 1 --out OUT.blend
    .venv/bin/python -m addon.cli flip RESULT.json --player 1 --frame 40 --legs
    .venv/bin/python -m addon.cli overlay CAPTURE RESULT.json --out overlays [--frames 1,10-20]
    .venv/bin/python -m addon.cli demo [--out demo]
    blender -b --python addon/cli.py -- check CAPTURE

Exit codes: 0 success, 1 a score below the thresholds, 2 bad input (the message says what), 130 interrupted.
`--help` lists examples.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script, e.g. `blender -b --python addon/cli.py -- ...`
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    __package__ = "addon"

from .core.errors import SpacetimeError  # noqa: E402
from .core.progress import TextProgress  # noqa: E402,F401  (the progress bar of every command)

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def cmd_check(args) -> int:
    from .core.capture.format import Capture

    capture = Capture.open(args.capture)
    print(f"{capture.root}: {len(capture.cameras)} cameras ({', '.join(capture.camera_names)}), "
          f"frames {capture.frame_start}-{capture.frame_end} at {capture.fps:g} fps, "
          f"players {', '.join(str(p.id) for p in capture.players) or 'none listed'}")
    for cam in capture.cameras:
        print(f"  {cam.name}: {cam.width}x{cam.height}, f={cam.K[0, 0]:.1f}px, footage: {capture.footage_kind(cam.name) or 'none'}")
    if args.deep:
        seen = capture.validate(progress=TextProgress("checking masks"))
        for pid, n in seen.items():
            print(f"  player {pid}: in {n} camera-frames")
    print("OK")
    return 0


def cmd_score(args) -> int:
    from .core.results.joints import read_joints
    from .core.results.metrics import score

    scores = score(read_joints(args.gt), read_joints(args.result))
    if args.json:
        print(json.dumps(scores))
    else:
        print(f"MPJPE {scores['mpjpe_mm']:.1f} mm, root-relative {scores['rr_mpjpe_mm']:.1f} mm, "
              f"PCK@150 {scores['pck150']:.3f}, flips arms {scores['flip_rate_arms']:.3f} legs {scores['flip_rate_legs']:.3f}, "
              f"coverage {scores['coverage']:.3f}")
        for failure in scores["failures"]:
            print(f"FAILED: {failure}")
    return 0 if scores["ok"] else 1


def cmd_calibration(args) -> int:
    from .core.capture.calibration import read_calibration, write_calibration

    from .core.atomic import check_output

    if not (math.isfinite(args.units_to_metres) and 1e-6 <= args.units_to_metres <= 1e6):
        raise SpacetimeError(f"--units-to-metres must be a positive scale such as 0.001 (millimetres), "
                             f"not {args.units_to_metres:g}")
    check_output(args.output, "OUT")
    cameras = read_calibration(args.input, args.units_to_metres)
    write_calibration(args.output, cameras)
    print(f"wrote {len(cameras)} cameras to {args.output}")
    return 0


def parse_videos(items: list[str]) -> dict[str, str]:
    """--video CAM=PATH (or PATH, named after its file) as {camera: path}."""
    videos = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep:
            path, name = item, Path(item).stem
        if not name or not path:
            raise SpacetimeError(f"--video takes CAMERA=PATH such as cam_left=left.mp4, not {item!r}")
        if name in videos:
            raise SpacetimeError(f"--video: camera {name!r} is given twice")
        videos[name] = path
    return videos


def parse_frame_list(text: str | None, capture) -> list[int] | None:
    """--frames 1,5,10-20 (None: every frame)."""
    if text is None:
        return None
    frames = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        if not a.isdigit() or (sep and not b.isdigit()):
            raise SpacetimeError(f"--frames takes frame numbers and ranges such as 1,5,10-20, not {text!r}")
        lo, hi = int(a), int(b) if sep else int(a)
        if hi < lo:
            raise SpacetimeError(f"--frames: {part!r} is not a range from low to high")
        if hi - lo > 10_000_000:
            raise SpacetimeError(f"--frames: {part!r} spans more than 10 million frames")
        frames.extend(range(lo, hi + 1))
    return sorted(set(frames))


def cmd_prepare(args) -> int:
    from .core.capture.calibration import read_calibration
    from .core.capture.prepare import PrepareSettings, prepare

    if not (math.isfinite(args.units_to_metres) and 1e-6 <= args.units_to_metres <= 1e6):
        raise SpacetimeError(f"--units-to-metres must be a positive scale such as 0.001 (millimetres), "
                             f"not {args.units_to_metres:g}")
    if not 0 <= args.frame_start <= 1_000_000_000:
        raise SpacetimeError(f"--frame-start must be from 0 to 1e9, not {args.frame_start}")
    videos = parse_videos(args.video)
    cameras = read_calibration(args.calibration, args.units_to_metres)
    offsets = {}
    for item in args.offset or []:
        name, _sep, value = item.partition("=")
        if not value.isdigit() or name not in videos:
            raise SpacetimeError(f"--offset takes CAMERA=FRAMES for a camera given with --video, not {item!r}")
        offsets[name] = int(value)
    settings = PrepareSettings(segmenter=args.segmenter, frame_start=args.frame_start, frame_count=args.frames,
                               fit_footage=args.fit_footage, fps=args.fps, copy_footage=not args.no_footage,
                               frame_offsets=offsets)
    report = prepare(videos, cameras, args.out, settings, progress=TextProgress(f"preparing {Path(args.out).name}"))
    print(f"wrote {args.out}: {report['players']} player(s), {report['frames']} frames "
          f"({args.frame_start}-{args.frame_start + report['frames'] - 1}) at {report['fps']:g} fps, "
          f"{len(report['cameras'])} cameras; {report['merged_detections']} merged silhouettes labelled unknown (255)")
    for pid, info in sorted(report["tracks"].items()):
        print(f"  player {pid}: from frame {info['first_frame']}, seen alone in {info['frames_seen']} frames, "
              f"by {', '.join(info['cameras'])}")
    return 0


def cmd_relabel(args) -> int:
    from .core.capture.format import Capture
    from .core.capture.relabel import relabel

    capture = Capture.open(args.capture)
    cameras = [c.strip() for c in args.camera.split(",")] if args.camera else None
    done = relabel(capture, args.source, args.target, parse_frame_list(args.frames, capture), cameras,
                   progress=TextProgress("relabelling"))
    print(f"player {args.source} -> {args.target} in {done['changed']} mask(s); the masks before are in {done['backup']}"
          + (f"; player {args.source} is gone from the capture" if done["removed"] else ""))
    print(f"refit the changed players: estimate {capture.root} --players "
          f"{','.join(str(p) for p in done['players'] if p != args.source or not done['removed'])} --out ...")
    return 0


def cmd_overlay(args) -> int:
    from .core.atomic import check_output
    from .core.capture.format import Capture
    from .core.results.joints import read_joints
    from .core.results.overlay import write_overlays

    capture = Capture.open(args.capture)
    result = read_joints(args.result)
    check_output(args.out, "--out", folder=True, protect=capture.root)
    frames = parse_frame_list(args.frames, capture)
    written = write_overlays(capture, result, args.out, frames, crop=args.crop,
                             progress=TextProgress("drawing overlays"))
    print(f"wrote {len(written)} overlay image(s) in {args.out} (<camera>/<frame>.png)")
    return 0


def parse_players(text: str | None, numeric: bool = True) -> list | None:
    """--players 1,2,5 as a list (None: every listed player)."""
    from .core.capture.format import MAX_PLAYER_ID

    if text is None:
        return None
    items = [p.strip() for p in text.split(",")]
    if not items or any(not p for p in items):
        raise SpacetimeError(f"--players takes comma-separated player ids such as 1,2, not {text!r}")
    if numeric:
        if not all(p.isdigit() and 1 <= int(p) <= MAX_PLAYER_ID for p in items):
            raise SpacetimeError(f"--players takes player ids from 1 to {MAX_PLAYER_ID} such as 1,2, not {text!r}")
        return [int(p) for p in items]
    return items


# The options of EstimateSettings' fields each command takes: their help, range and default are the fields'.
ESTIMATE_OPTIONS = ("stages", "players", "window", "hypotheses", "evidence", "iterations", "body_width")
TUNE_OPTIONS = ("window", "hypotheses", "iterations")  # tune fits the captures' players with these, then tunes


def option_of(name: str) -> str:
    """The command line's name of an EstimateSettings field."""
    return "--" + name.replace("_", "-")


def add_settings_options(parser, names) -> None:
    """Options for these EstimateSettings fields, generated from their metadata (not given: the field's default)."""
    from .core.estimate.settings import EstimateSettings, spec_of

    defaults = EstimateSettings()
    for name in names:
        spec, default = spec_of(name), getattr(defaults, name)
        shown = "" if default is None else f" (default {','.join(default) if isinstance(default, tuple) else default})"
        kind = {"int": {"type": int}, "float": {"type": float}, "choice": {"choices": spec.choices}}.get(spec.kind, {})
        parser.add_argument(option_of(name), default=None, help=f"{spec.help}: {spec.describe()}{shown}", **kind)


def settings_from(args, names, base):
    """``base`` (EstimateSettings) with the options of ``names`` that were given, validated: an error names the
    option and its range."""
    from dataclasses import replace

    from .core.estimate.settings import spec_of

    given = {}
    for name in names:
        value = getattr(args, name)
        if value is None:
            continue
        kind = spec_of(name).kind
        if kind == "ints":  # the only list of numbers is the players'
            value = tuple(parse_players(value))
        elif kind == "choices":
            value = tuple(s.strip() for s in value.split(",") if s.strip())
            if not value:
                raise SpacetimeError(f"{option_of(name)} names none of {', '.join(spec_of(name).choices)}")
        given[name] = value
    return replace(base, **given).validate(name_of=option_of)


def check_jobs(jobs: int) -> None:
    if not 1 <= jobs <= 256:
        raise SpacetimeError(f"--jobs must be from 1 to 256 processes, not {jobs}")


def cmd_estimate(args) -> int:
    from .core.atomic import check_output
    from .core.database.format import DEFAULT_DATABASE
    from .core.estimate.pipeline import run
    from .core.estimate.settings import EstimateSettings
    from .core.estimate.tuning import load_weights

    database = Path(args.database) if args.database else DEFAULT_DATABASE
    if not (database / "header.json").is_file():
        raise SpacetimeError(f"no pose database at {database}: build it with `make database` or pass --database")
    base = EstimateSettings.paper() if args.paper_optimiser else load_weights(args.weights).settings()
    settings = settings_from(args, ESTIMATE_OPTIONS, base)
    check_jobs(args.jobs)
    check_output(args.out, "--out", protect=args.capture if Path(args.capture).is_dir() else None)
    if args.blend:
        check_output(args.blend, "--blend", protect=args.capture if Path(args.capture).is_dir() else None)
    if args.scheduler:
        return _estimate_on_dask(args, database, settings)
    if args.resume:
        from .core.results.edits import resume

        joints = resume(Path(args.capture), Path(args.resume), Path(args.out), database, settings)
    else:
        joints = run(Path(args.capture), Path(args.out), database, settings, progress=TextProgress("fitting players"),
                     jobs=args.jobs, warn=lambda line: print(f"warning: {line}", file=sys.stderr))
    fitted = {pid: len(t.frames) for pid, t in joints.players.items()}
    print(f"wrote {args.out}: " + ", ".join(f"player {p}: {n} frames" for p, n in fitted.items())
          + f" in {joints.extra['timings']['total_s']:.1f} s")
    if args.blend:
        from .blender_env import import_blender_layer

        blend = import_blender_layer("blend_file").write_blend(Path(args.capture), Path(args.out), Path(args.blend))
        print(f"wrote {blend}")
    return 0


def _estimate_on_dask(args, database, settings) -> int:
    """estimate --scheduler: the match in tasks (one player x one window) on a Dask cluster, resumable."""
    from .core.estimate.chunked import local_client, run_chunked
    from .core.estimate.settings import STAGES

    if args.resume or args.blend or settings.stages != STAGES:
        raise SpacetimeError("--scheduler runs all three stages and writes result.json; without --resume, --blend "
                             "or --stages (open the result in Blender afterwards)")
    if not 0 <= args.overlap <= 500:
        raise SpacetimeError(f"--overlap must be from 0 to 500 frames, not {args.overlap}")
    if args.lengths_frames < 0:
        raise SpacetimeError(f"--lengths-frames must be 0 or more frames, not {args.lengths_frames}")
    if not 1 <= args.initial_frames <= 100000:
        raise SpacetimeError(f"--initial-frames must be from 1 to 100000 frames, not {args.initial_frames}")
    client = local_client(args.scheduler)
    try:
        if client.dashboard_link:
            print(f"Dask dashboard: {client.dashboard_link}", file=sys.stderr)
        summary = run_chunked(Path(args.capture), Path(args.out), database, client, settings, args.chunk_frames,
                              args.overlap, progress=TextProgress("tasks"), lengths_frames=args.lengths_frames,
                              initial_frames=args.initial_frames, read_back=False)  # a match's is tens of GB
    finally:
        cluster = getattr(client, "cluster", None)
        client.close()
        if cluster is not None:
            cluster.close()
    for line in summary["failed"]:
        print(f"warning: {line}", file=sys.stderr)
    fitted = summary["fitted_frames"]
    print(f"wrote {args.out}: " + ", ".join(f"player {p}: {n} frames" for p, n in fitted.items())
          + f" in {summary['seconds']:.1f} s ({summary['computed']} tasks computed, {summary['skipped']} already done, "
            f"{len(summary['failed'])} failed; peak worker memory {summary['peak_rss_mb']:.0f} MB)")
    return 0


def cmd_export(args) -> int:
    from .core.results.bvh_export import write_bvh
    from .core.results.joints import read_joints

    from .core.atomic import check_output
    from .core.results.joints import result_fps

    out = check_output(args.out, "--out", folder=True)
    if not (math.isfinite(args.fps) and 1 <= args.fps <= 1000):
        raise SpacetimeError(f"--fps must be from 1 to 1000, not {args.fps:g}")
    result = read_joints(args.result)
    if not any(len(t.frames) for t in result.players.values()):
        raise SpacetimeError(f"{args.result} has no fitted frame of any player: nothing to export")
    fps = result_fps(result, args.fps, where=str(args.result))
    from .core.results.bvh_export import check_span

    for pid, track in result.players.items():
        check_span(track.frames, f"{args.result}: player {pid}")
    out.mkdir(parents=True, exist_ok=True)
    if args.format.startswith("bvh"):
        naming = "mixamo" if args.format == "bvh-mixamo" else "cmu"
        for pid, track in result.players.items():
            if len(track.frames):
                try:
                    write_bvh(out / f"player_{pid}.bvh", track.frames, track.positions, fps, naming)
                except SpacetimeError as exc:
                    raise SpacetimeError(f"{args.result}: player {pid}: {exc}") from None
    else:
        from .blender_env import import_bpy

        bpy = import_bpy()

        from .blender import armature

        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.context.scene.render.fps = int(round(fps))
        from .blender_env import blender_chatter_muted

        with blender_chatter_muted():
            for obj in armature.players_from_result(bpy.context.scene, result):
                armature.export_armature(obj, out / f"player_{obj[armature.PLAYER_PROP]}.{args.format}", args.format)
    print(f"wrote {args.format} of {len(result.players)} player(s) to {out}")
    return 0


def cmd_retarget(args) -> int:
    """retarget: a fitted player's motion onto the armature of a user's .blend, saved as a new .blend (+ FBX/glTF)."""
    import os

    from .core.results import retarget as rt
    from .core.atomic import atomic_path, check_output
    from .core.results.joints import read_joints, result_fps

    result = read_joints(args.result)
    if args.player not in result.players:
        raise SpacetimeError(f"{args.result}: no player {args.player!r} (players: {', '.join(result.players) or 'none'})")
    track = result.players[args.player]
    if len(track.frames) < 2:
        raise SpacetimeError(f"{args.result}: player {args.player} has {len(track.frames)} fitted frame(s): nothing to retarget")
    fps = result_fps(result, 25.0, where=str(args.result))
    target = Path(args.target)
    if not target.exists():
        raise SpacetimeError(f"--target {target} does not exist")
    if not target.is_file() or target.suffix.lower() != ".blend":
        raise SpacetimeError(f"--target {target}: not a .blend file")
    if Path(args.out).resolve() == target.resolve():
        raise SpacetimeError(f"--out {args.out} is the --target file: write the retargeted rig to a new .blend")
    if Path(args.out).suffix.lower() != ".blend":
        raise SpacetimeError(f"--out {args.out}: the output is a .blend file")
    out = check_output(args.out, "--out")
    export, fmt = None, None
    if args.export:
        fmt = Path(args.export).suffix.lower().lstrip(".")
        if fmt not in ("fbx", "glb", "gltf"):
            raise SpacetimeError(f"--export {args.export}: the format is chosen by the suffix, .fbx, .glb or .gltf")
        export = check_output(args.export, "--export")
    bone_map = rt.read_map(args.map) if args.map else None
    settings = rt.RetargetSettings(in_place=args.in_place, foot_lock=not args.no_foot_lock,
                                   feet_on_floor=not args.no_floor)

    from .blender_env import blender_chatter_muted, import_bpy, interrupts_deferred

    bpy = import_bpy()
    from .blender import retarget_ops

    with blender_chatter_muted():
        try:
            bpy.ops.wm.open_mainfile(filepath=str(target.resolve()), load_ui=False)
        except RuntimeError as exc:
            raise SpacetimeError(f"--target {target}: Blender cannot open it ({str(exc).strip().splitlines()[-1]})") from None
    obj = bpy.data.objects.get(args.armature)
    if obj is None or obj.type != "ARMATURE":
        armatures = [o.name for o in bpy.data.objects if o.type == "ARMATURE"]
        raise SpacetimeError(f"{target}: no armature {args.armature!r} "
                             f"(armatures: {', '.join(armatures) or 'none'})")
    if bone_map is None:
        bone_map = retarget_ops.auto_map(obj)
    rt.check_bone_map(bone_map, obj.data.bones, f"{target}: armature {obj.name}")
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = int(round(fps)), round(fps) / fps
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = obj
    action = retarget_ops.retarget(scene, obj, track.positions, track.frames, fps, bone_map, settings,
                                   f"Player {args.player} -> {obj.name}")
    with blender_chatter_muted():
        with atomic_path(out) as tmp:
            os.unlink(tmp)  # Blender writes a fresh file: no .blend1 backup of the empty placeholder
            with interrupts_deferred():
                bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, copy=True)
        if export is not None:
            retarget_ops.export_rig(obj, export, fmt)
    planted = sum(len(r) for r in action["spacetime_planted"].values())
    print(f"wrote {out}: action {action.name!r} on {obj.name}, frames {int(track.frames[0])}-{int(track.frames[-1])}, "
          f"{len(bone_map)} bones mapped, root scaled {action['spacetime_scale']:.3f}, {planted} planted foot run(s)"
          + (f"; {export}" if export is not None else ""))
    return 0


def cmd_billboards(args) -> int:
    from .core.results.billboards import export
    from .core.capture.format import Capture
    from .core.database.format import DEFAULT_DATABASE, PoseDatabase
    from .core.results.joints import read_joints
    from .core.database.template import template_from_database

    database = Path(args.database) if args.database else DEFAULT_DATABASE
    if not (database / "header.json").is_file():
        raise SpacetimeError(f"no pose database at {database} (its template skins the players): pass --database")
    template = template_from_database(PoseDatabase.load(database))
    from .core.atomic import check_output

    result = read_joints(args.result)
    players = parse_players(args.players) or list(result.players)
    named = [p for p in players if not str(p).isdigit()]  # the masks label players by number
    if named:
        raise SpacetimeError(f"{args.result}: player id(s) {', '.join(map(repr, named))[:200]} are not numbers: "
                             f"billboards cut each player out of the masks by its number")
    check_output(args.out, "--out", folder=True, protect=args.capture if Path(args.capture).is_dir() else None)
    out = export(Capture.open(args.capture), result, template, args.out, players,
                 progress=TextProgress("billboards"))
    print(f"wrote {out} (index.json and per player, frame and camera an RGBA crop and a part-label image)")
    return 0


def cmd_flip(args) -> int:
    from .core.results.edits import flip_in_result

    backup = flip_in_result(Path(args.result), args.player, args.frame, args.arms, args.legs)
    print(f"flipped {'arms' if args.arms else ''}{' and ' if args.arms and args.legs else ''}{'legs' if args.legs else ''} "
          f"of player {args.player} from frame {args.frame} in {args.result} (before: {backup})")
    return 0


def cmd_tune(args) -> int:
    from .core.database.format import DEFAULT_DATABASE, PoseDatabase
    from .core.estimate.tuning import load_weights, save_weights, tune

    database = Path(args.database) if args.database else DEFAULT_DATABASE
    if not (database / "header.json").is_file():
        raise SpacetimeError(f"no pose database at {database}: build it with `make database` or pass --database")
    from .core.atomic import check_output

    check_output(args.out, "--out")
    if args.budget < 1 or args.budget > 10000:
        raise SpacetimeError(f"--budget must be from 1 to 10000 evaluations, not {args.budget}")
    annotations = {}
    for item in args.annotations or []:
        name, sep, path = item.partition("=")
        if not sep:
            raise SpacetimeError(f"--annotations takes CAPTURE_NAME=FILE, not {item!r}")
        annotations[name] = Path(path)
    settings = settings_from(args, TUNE_OPTIONS, load_weights(args.start).settings())
    weights = tune([Path(c) for c in args.captures], PoseDatabase.load(database), settings, folds=args.folds,
                   budget=args.budget, annotations=annotations, log=lambda line: print(line, file=sys.stderr))
    save_weights(args.out, weights)
    tuned = weights.tuned
    print(f"wrote {args.out}: 2D joint error {tuned['start_objective']:.3f} % -> {tuned['objective_percent_of_height']:.3f} % "
          f"of the player's height on {len(tuned['captures'])} capture(s) in {tuned['seconds']:.0f} s")
    for fold in tuned["cross_validation"]:
        before = sum(fold["held_out_before"].values()) / len(fold["held_out_before"])
        after = sum(fold["held_out_after"].values()) / len(fold["held_out_after"])
        print(f"  held out {', '.join(fold['held_out'])}: {before:.3f} % -> {after:.3f} %")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(Path(args.out))


class OneLineParser(argparse.ArgumentParser):
    """Usage mistakes in one line, like every other error of the tool (the full usage is one --help away)."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


EXAMPLES = """examples:
  spacetime-pose prepare --video left=left.mp4 --video right=right.mp4 --calibration cams.qca.txt --out CAPTURE
  spacetime-pose check demo/capture --deep
  spacetime-pose estimate demo/capture --out result.json --blend result.blend
  spacetime-pose estimate CAPTURE --out result.json --players 3,7 --jobs 2
  spacetime-pose flip result.json --player 3 --frame 40 --legs
  spacetime-pose overlay CAPTURE result.json --out overlays/ --frames 1,20-30 --crop
  spacetime-pose estimate CAPTURE --resume result.json --stages optimise --out refit.json
  spacetime-pose export result.json --format fbx --out exports/
  spacetime-pose calibration cameras.toml CAPTURE/capture.json
  blender -b --python addon/cli.py -- check CAPTURE

exit codes:
  0    success
  1    score: the result fails the format's thresholds (the FAILED lines say which)
  2    bad input or a failed write: one line on stderr names the file and the problem
  130  interrupted (Ctrl-C); the previous output is left as it was
"""


def build_parser() -> argparse.ArgumentParser:
    from .core.database.format import DEFAULT_DATABASE

    database_help = f"pose database folder (default: {DEFAULT_DATABASE}; `make database` or the Database panel builds it)"
    parser = OneLineParser(prog="spacetime-pose", description="Space-Time Pose headless tools: fit football players' "
                           "3D motion to silhouettes from two or three calibrated cameras.", epilog=EXAMPLES,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser, metavar="COMMAND")
    p = sub.add_parser("check", help="check a capture folder (capture.json, cameras, mask files)")
    p.add_argument("capture", help="capture folder (or its capture.json)")
    p.add_argument("--deep", action="store_true", help="also decode every mask and footage: sizes, bit depth, players")
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("score", help="score a result.json against a gt.json (MPJPE, PCK, flip rates)")
    p.add_argument("gt", help="gt.json: the true joints (spacetime-joints/1)")
    p.add_argument("result", help="result.json: the fitted joints")
    p.add_argument("--json", action="store_true", help="print the scores as one JSON object")
    p.set_defaults(func=cmd_score)
    p = sub.add_parser("calibration", help="convert a calibration between TOML, OpenCV YAML/XML and capture.json")
    p.add_argument("input", help="calibration to read: .toml (Pose2Sim/anipose), .yml/.yaml/.xml (OpenCV), capture.json")
    p.add_argument("output", help="file to write: .toml, .yml/.yaml/.xml, or an existing capture.json whose cameras "
                                  "are replaced (the old file is kept beside it)")
    p.add_argument("--units-to-metres", type=float, default=1.0,
                   help="scale of the input's translations to metres (0.001 for millimetres; default 1)")
    p.set_defaults(func=cmd_calibration)
    p = sub.add_parser("prepare", help="make a capture from footage and a calibration: player masks and identities",
                       description="Segment the players in each camera's footage, follow them across cameras and frames, "
                                   "and write a capture folder (capture.json, masks/, footage/). Frame i of every video "
                                   "(from 0) is capture frame FRAME_START + i.")
    p.add_argument("--video", action="append", required=True, metavar="CAMERA=PATH",
                   help="one camera's footage (a video, or a folder of numbered images); repeat per camera. The "
                        "camera name is the calibration's (PATH alone: named after the file)")
    p.add_argument("--calibration", required=True,
                   help="the cameras: .toml, .yml/.yaml/.xml (OpenCV), .qca.txt (Qualisys) or a capture.json")
    p.add_argument("--out", required=True, help="the capture folder to write (must not exist or be empty)")
    p.add_argument("--segmenter", choices=["pitch", "person"], default="pitch",
                   help="pitch: broadcast football (grass model, static background; default); person: footage "
                        "without a pitch (a lab, a gym, a street), MediaPipe Pose per person (make person-segmenter)")
    p.add_argument("--frame-start", type=int, default=1, help="capture frame number of each video's first frame (default 1)")
    p.add_argument("--frames", type=int, default=None,
                   help="use the first N frames of each video (default: all; the videos must then be equally long)")
    p.add_argument("--offset", action="append", metavar="CAMERA=FRAMES",
                   help="skip this many frames at the start of one camera's video, so that the videos start together")
    p.add_argument("--fit-footage", choices=["pad", "crop"], default=None,
                   help="bring footage a few pixels off the calibration's size to it (e.g. 1080 vs 1088 rows): pad "
                        "repeats the last rows/columns, crop drops them; pixel (0, 0) stays")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the videos')")
    p.add_argument("--units-to-metres", type=float, default=1.0,
                   help="scale of the calibration's translations to metres (0.001 for millimetres; default 1)")
    p.add_argument("--no-footage", action="store_true", help="do not copy the footage into the capture")
    p.set_defaults(func=cmd_prepare)
    p = sub.add_parser("relabel", help="fix identities in a capture's masks: give a player's pixels another id (or merge two)")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--from", dest="source", type=int, required=True, help="the player id to change (255: unknown foreground, e.g. merged silhouettes)")
    p.add_argument("--to", dest="target", type=int, required=True, help="the id it becomes (an existing id: a merge)")
    p.add_argument("--frames", default=None, help="only these frames, such as 40-120 (default: every frame)")
    p.add_argument("--camera", default=None, help="only these cameras, comma-separated (default: every camera)")
    p.set_defaults(func=cmd_relabel)
    p = sub.add_parser("overlay", help="draw fitted skeletons over every camera's footage (or masks) to judge a fit")
    p.add_argument("capture", help="capture folder")
    p.add_argument("result", help="result.json with the fitted players")
    p.add_argument("--out", required=True, help="folder for <camera>/<frame>.png (made if missing)")
    p.add_argument("--frames", default=None, help="frames to draw, such as 1,5,10-20 (default: every frame)")
    p.add_argument("--crop", action="store_true", help="crop each image to the players, enlarged 3x")
    p.set_defaults(func=cmd_overlay)
    p = sub.add_parser("estimate", help="fit the players of a capture and write result.json")
    p.add_argument("capture", help="capture folder (spacetime-capture/1)")
    p.add_argument("--out", required=True, help="result.json to write (atomically; never inside the capture's masks)")
    p.add_argument("--database", default=None, help=database_help)
    add_settings_options(p, ESTIMATE_OPTIONS)
    from .core.estimate.chunked import (DEFAULT_CHUNK_FRAMES, DEFAULT_INITIAL_FRAMES, DEFAULT_LENGTHS_FRAMES,
                                        DEFAULT_OVERLAP)

    p.add_argument("--blend", default=None, metavar="OUT.blend",
                   help="also write a .blend with the cameras, footage, masks and keyed armatures")
    p.add_argument("--jobs", type=int, default=1, help="fit players in this many processes, 1 to 256 (default 1)")
    p.add_argument("--resume", default=None, metavar="RESULT_JSON",
                   help="rerun the later stages of --stages (consistency, optimise) from a stored result, "
                        "without matching again; the optimisation starts from its reported joints")
    p.add_argument("--weights", default="default", metavar="default|paper|WEIGHTS_JSON",
                   help="weights of eq. 2 and eq. 4: the shipped (tuned) set, Table I of the paper, or a file from `tune`")
    p.add_argument("--paper-optimiser", action="store_true",
                   help="the optimisation as printed: Table I's weights, J+ filling, frame-to-frame temporal terms")
    p.add_argument("--scheduler", default=None, metavar="local:N|tcp://HOST:PORT",
                   help="run in tasks (one player x one window) on Dask: a LocalCluster of N workers or a running "
                        "scheduler; parts go to OUT.parts/ and a rerun skips those done (needs dask[distributed])")
    p.add_argument("--chunk-frames", type=int, default=DEFAULT_CHUNK_FRAMES,
                   help=f"with --scheduler: frames per optimisation window (default {DEFAULT_CHUNK_FRAMES})")
    p.add_argument("--overlap", type=int, default=DEFAULT_OVERLAP,
                   help=f"with --scheduler: frames each optimisation window reaches into its neighbours (default "
                        f"{DEFAULT_OVERLAP})")
    p.add_argument("--lengths-frames", type=int, default=DEFAULT_LENGTHS_FRAMES,
                   help=f"with --scheduler: frames of each player's track the bone lengths are refined on, spread over "
                        f"it (0: the sequence task's robust lengths; default {DEFAULT_LENGTHS_FRAMES})")
    p.add_argument("--initial-frames", type=int, default=DEFAULT_INITIAL_FRAMES,
                   help=f"with --scheduler: frames per initial-stage task, all players at once (default "
                        f"{DEFAULT_INITIAL_FRAMES})")
    p.set_defaults(func=cmd_estimate)
    p = sub.add_parser("export", help="write a result's players as BVH, FBX or glTF")
    p.add_argument("result", help="result.json to export")
    p.add_argument("--format", choices=["bvh", "bvh-mixamo", "fbx", "glb"], default="bvh",
                   help="bvh (CMU bone names), bvh-mixamo (Mixamo names), fbx or glb (through Blender); default bvh")
    p.add_argument("--out", required=True, help="folder for player_<id>.<format> (made if missing)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate when the result does not say (default 25)")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("retarget", help="put a fitted player's motion on your character's armature (Rigify, Mixamo, ...)",
                       description="Retarget a fitted player onto an armature of a .blend: a new action on it, rotations "
                                   "relative to its rest pose (T or A), the root scaled by leg length, planted feet "
                                   "pinned; saved as a new .blend (and optionally FBX/glTF of the rig).")
    p.add_argument("result", help="result.json with the fitted players")
    p.add_argument("--target", required=True, metavar="FILE.blend", help="the .blend holding your armature (not changed)")
    p.add_argument("--armature", required=True, help="the armature object's name in that file")
    p.add_argument("--player", required=True, help="the player's id as in the result")
    p.add_argument("--out", required=True, metavar="OUT.blend", help=".blend to write with the retargeted action")
    p.add_argument("--export", default=None, metavar="OUT.fbx|OUT.glb", help="also export the retargeted rig")
    p.add_argument("--in-place", action="store_true", help="no horizontal root motion")
    p.add_argument("--no-foot-lock", action="store_true", help="do not pin planted feet")
    p.add_argument("--no-floor", action="store_true", help="do not offset the motion to put planted feet on z = 0")
    p.add_argument("--map", default=None, metavar="PRESET.json", help="bone map preset (default: found from the names)")
    p.set_defaults(func=cmd_retarget)
    p = sub.add_parser("billboards", help="export articulated billboards (per-part crops and camera-facing quads)")
    p.add_argument("capture", help="capture folder whose footage is cut into billboards")
    p.add_argument("result", help="result.json with the fitted players")
    p.add_argument("--out", required=True, help="folder to write index.json and the per-player images into")
    p.add_argument("--database", default=None, help="the pose database whose template mesh skins the players "
                                                     f"(default: {DEFAULT_DATABASE})")
    p.add_argument("--players", default=None, help="comma-separated player ids (default: every fitted player)")
    p.set_defaults(func=cmd_billboards)
    p = sub.add_parser("flip", help="the one-click fix: swap a player's arms and/or legs from a frame to its segment's end")
    p.add_argument("result", help="result.json to fix in place (the file before is kept as <name>.before-flip-<n>.json)")
    p.add_argument("--player", required=True, help="the player's id as in the result")
    p.add_argument("--frame", type=int, required=True, help="first frame to flip (a fitted frame of the player)")
    p.add_argument("--arms", action="store_true", help="swap left and right arm")
    p.add_argument("--legs", action="store_true", help="swap left and right leg")
    p.set_defaults(func=cmd_flip)
    p = sub.add_parser("tune", help="tune the weights of eq. 2 and eq. 4 against annotated 2D joints (paper, section VI)",
                       description="Tune the weights on captures with annotated 2D joints (joints2d.json in the capture, "
                                   "--annotations, or a gt.json projected through truth_cameras.json). The objective is "
                                   "the mean 2D joint error of the fit, in percent of the player's height.")
    p.add_argument("captures", nargs="+", help="capture folders")
    p.add_argument("--out", required=True, help="weights.json to write (use it with estimate --weights)")
    p.add_argument("--database", default=None, help=database_help + "; hold the captures' motion out of it")
    p.add_argument("--annotations", nargs="*", metavar="CAPTURE_NAME=FILE", help="joints2d.json files per capture")
    p.add_argument("--folds", type=int, default=0, help="cross-validate over this many folds (0: no cross-validation)")
    p.add_argument("--budget", type=int, default=40, help="objective evaluations per search, 1 to 10000 (default 40)")
    p.add_argument("--start", default="default", metavar="default|paper|WEIGHTS_JSON", help="weights to start from")
    add_settings_options(p, TUNE_OPTIONS)
    p.set_defaults(func=cmd_tune)
    p = sub.add_parser("demo", help="run the pipeline end to end on the embedded default capture")
    p.add_argument("--out", default="demo", help="folder for the capture, result, report and demo.blend (default demo)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
        if "--" in argv:  # blender -b --python addon/cli.py -- ARGS
            argv = argv[argv.index("--") + 1:]
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except SpacetimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # permission denied, disk full, a folder where a file should be: one line, not a traceback
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        print(f"error: out of memory running {args.command}: the input is larger than this machine can hold",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
