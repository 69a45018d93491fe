"""The README's retargeting picture (docs/retarget.png): the real lab recording's fitted person on a Rigify character.

    .venv/bin/python -m bench.readme_picture [--reuse bench/out/real] [--work bench/out/readme_picture]
        [--frames 20,35,85] [--camera cam01] [--out docs/retarget.png]

The footage is tests/data/real_lab_4cam, prepared and estimated as a user runs it (`prepare --segmenter person
--fit-footage pad`, then `estimate` with the default database); `--reuse DIR` takes DIR/capture and DIR/result.json
of an earlier run instead (`make bench-real` leaves them in bench/out/real). The character is the MakeHuman base mesh
(data/makehuman) bound with automatic weights to the rig the bundled Rigify generates from its human metarig (the
face and fingers left out), after the metarig's bones are moved onto the mesh's joints. It is scaled to the fitted
player's leg length and stands where he starts, so the retargeted motion lands on him in the camera. The motion goes
on through the product's own `addon.cli retarget` with its defaults (feet on the floor, planted feet pinned: this
clip has none). Workbench renders the character from the capture's calibrated camera (set up by the add-on's
scene_io); each frame is shown as the footage beside the render over the dimmed footage, and the IoU of the render
and the person's mask is printed. The character's proportions are the template's, not the person's: with equal
legs its shoulders sit higher than his in the picture. Needs `make person-segmenter` and `make database`.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.bench_real import _run  # noqa: E402

FOOTAGE = ROOT / "tests" / "data" / "real_lab_4cam"
RIG = "rig"  # the name Rigify gives the rig it generates
CHARACTER = "Character"
COLOUR = (0.15, 0.40, 0.80)  # blue: unlike skin, it stands out from the person and the dimmed lab
PANEL_HEIGHT = 400  # px per panel in the picture


# --------------------------------------------------------------------------- #
# The fit
# --------------------------------------------------------------------------- #
def fitted_capture(work: Path, reuse: Path | None) -> tuple[Path, Path]:
    """(capture folder, result.json) of the real recording: an earlier run's, or prepared and estimated now."""
    if reuse is not None:
        capture, result = reuse / "capture", reuse / "result.json"
        if not (capture / "capture.json").is_file() or not result.is_file():
            raise SystemExit(f"--reuse {reuse}: needs capture/capture.json and result.json in it")
        return capture, result
    capture, result = work / "capture", work / "result.json"
    videos = sorted((FOOTAGE / "videos").glob("*.mp4"))
    calibration = next((FOOTAGE / "calibration").glob("*"))
    if capture.exists():
        import shutil

        shutil.rmtree(capture)
    work.mkdir(parents=True, exist_ok=True)
    print(f"prepare: {len(videos)} videos", flush=True)
    _run(["prepare", *[a for v in videos for a in ("--video", f"{v.stem}={v}")], "--calibration", str(calibration),
          "--out", str(capture), "--segmenter", "person", "--fit-footage", "pad"])
    print("estimate", flush=True)
    _run(["estimate", str(capture), "--out", str(result)])
    return capture, result


# --------------------------------------------------------------------------- #
# The character
# --------------------------------------------------------------------------- #
def _along(points: np.ndarray, fractions) -> np.ndarray:
    """Points at ``fractions`` of the arc length of a polyline."""
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    return np.array([[np.interp(f * cum[-1], cum, points[:, k]) for k in range(3)] for f in fractions])


def metarig_targets(template, metarig_bones: dict) -> dict:
    """World (head, tail) on the template body for the metarig bones that drive it: the spine, neck and head
    resampled along the template's chain, the limbs on its joints, the heels and toe tips on the mesh's feet."""
    from addon.core.skeleton import CMU_SKELETON

    head = {n: template.heads[j] for j, n in enumerate(CMU_SKELETON.joints)}
    tail = {n: template.tails[j] for j, n in enumerate(CMU_SKELETON.joints)}
    chain = ["spine", "spine.001", "spine.002", "spine.003"]
    rest = np.array([metarig_bones[b][0] for b in chain] + [metarig_bones[chain[-1]][1]])
    lengths = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(rest, axis=0), axis=1))]
    spine = _along(np.array([head["Hips"], head["LowerBack"], head["Spine"], head["Spine1"], tail["Spine1"]]),
                   lengths / lengths[-1])
    out = {b: (spine[k], spine[k + 1]) for k, b in enumerate(chain)}
    out.update({"spine.004": (head["Neck"], tail["Neck"]), "spine.005": (head["Neck1"], tail["Neck1"]),
                "spine.006": (head["Head"], tail["Head"])})
    v = template.vertices
    for s, side, sign in (("L", "Left", 1.0), ("R", "Right", -1.0)):
        out[f"shoulder.{s}"] = (head[f"{side}Shoulder"], tail[f"{side}Shoulder"])
        out[f"upper_arm.{s}"] = (head[f"{side}Arm"], tail[f"{side}Arm"])
        out[f"forearm.{s}"] = (head[f"{side}ForeArm"], tail[f"{side}ForeArm"])
        out[f"hand.{s}"] = (head[f"{side}Hand"], tail[f"{side}FingerBase"])  # wrist to knuckles: the whole palm
        out[f"thigh.{s}"] = (head[f"{side}UpLeg"], tail[f"{side}UpLeg"])
        out[f"shin.{s}"] = (head[f"{side}Leg"], tail[f"{side}Leg"])
        ankle, ball = head[f"{side}Foot"], head[f"{side}ToeBase"]
        out[f"foot.{s}"] = (ankle, ball)
        foot = v[(np.abs(v[:, 0] - ball[0]) < 0.06) & (v[:, 2] < ankle[2])]  # this foot's vertices below the ankle
        out[f"toe.{s}"] = (ball, np.array([ball[0], foot[:, 1].min(), ball[2]]))  # the body faces -Y
        heel = np.array([ankle[0], foot[:, 1].max(), foot[:, 2].min()])
        out[f"heel.02.{s}"] = (heel - [0.04 * sign, 0, 0], heel + [0.04 * sign, 0, 0])
    return out


def fit_metarig(bpy, metarig, template) -> None:
    """Move the human metarig onto the template body: the face and the fingers go (the retarget never poses them),
    the driving bones go onto the body's joints, turned by the least rotation (their rolls follow), and the pelvis
    and breast bones move with their parents."""
    from addon.core.results.retarget import swing

    bpy.context.view_layer.objects.active = metarig
    bpy.ops.object.mode_set(mode="EDIT")
    bones = metarig.data.edit_bones
    rest = {b.name: (np.array(b.head), np.array(b.tail), np.array(b.z_axis)) for b in bones}
    targets = metarig_targets(template, rest)
    followers = {"pelvis.L": "spine", "pelvis.R": "spine", "breast.L": "spine.003", "breast.R": "spine.003"}
    for b in [b for b in bones if b.name not in targets and b.name not in followers]:
        bones.remove(b)
    connected = {b.name: b.use_connect for b in bones}
    for b in bones:
        b.use_connect = False
    turns = {}
    for name, (h, t) in targets.items():
        old_h, old_t, old_z = rest[name]
        turns[name] = (swing(old_t - old_h, t - h), np.linalg.norm(t - h) / np.linalg.norm(old_t - old_h))
        bones[name].head, bones[name].tail = h, t
        bones[name].align_roll(turns[name][0] @ old_z)
    for name, parent in followers.items():
        (turn, scale), p_old, (old_h, old_t, old_z) = turns[parent], rest[parent][0], rest[name]
        p_new = targets[parent][0]
        bones[name].head = p_new + scale * turn @ (old_h - p_old)
        bones[name].tail = p_new + scale * turn @ (old_t - p_old)
        bones[name].align_roll(turn @ old_z)
    for name, flag in connected.items():
        bones[name].use_connect = flag and np.allclose(bones[name].head, bones[name].parent.tail, atol=1e-4)
    bpy.ops.object.mode_set(mode="OBJECT")


def build_character(bpy, result_path: Path, player: str, out: Path) -> None:
    """A .blend with the Rigify rig ``rig`` and the template body skinned to it, sized and placed for the fit."""
    import addon_utils

    from addon.blender import retarget_ops
    from addon.core.database.template import load_template
    from addon.core.results import retarget as rt
    from addon.core.results.joints import read_joints, result_fps
    from addon.core.skeleton import FIT_JOINTS

    template = load_template()
    floor = template.vertices[:, 2].min()
    for array in (template.vertices, template.heads, template.tails):  # the soles on z = 0
        array[:, 2] -= floor
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    try:
        bpy.ops.object.armature_human_metarig_add()
        metarig = bpy.context.object
        fit_metarig(bpy, metarig, template)
        if bpy.ops.pose.rigify_generate() != {"FINISHED"}:
            raise SystemExit("Rigify could not generate the rig")
        bpy.ops.object.mode_set(mode="OBJECT")
        rig = bpy.data.objects[RIG]
        bpy.data.objects.remove(metarig)
        mesh = bpy.data.meshes.new(CHARACTER)
        mesh.from_pydata(template.vertices.tolist(), [], template.triangles.tolist())
        mesh.shade_smooth()
        body = bpy.data.objects.new(CHARACTER, mesh)
        bpy.context.scene.collection.objects.link(body)
        for o in bpy.context.scene.objects:
            o.select_set(False)
        body.select_set(True)
        rig.select_set(True)
        bpy.context.view_layer.objects.active = rig
        bpy.ops.object.parent_set(type="ARMATURE_AUTO")
        weighted = np.zeros(len(mesh.vertices), bool)
        for vertex in mesh.vertices:
            weighted[vertex.index] = any(g.weight > 0 for g in vertex.groups)
        if weighted.mean() < 0.99:  # bone heat fails quietly on some bones
            raise SystemExit(f"automatic weights reached {100 * weighted.mean():.1f} % of the body's vertices")
        # the character at the fitted player's leg length, its pelvis where his starts: the root then follows his
        result = read_joints(result_path)
        track = result.players[player]
        bone_map = retarget_ops.auto_map(rig)
        solved = rt.solve(track.positions, result_fps(result, 25.0, where=str(result_path)),
                          retarget_ops.rest_rig(rig, bone_map), bone_map, rt.RetargetSettings())
        rig.scale = (1.0 / solved.scale,) * 3
        bpy.context.view_layer.update()
        rest = retarget_ops.rest_rig(rig, bone_map)
        pelvis = 0.5 * (rest.heads["l_thigh"] + rest.heads["r_thigh"])
        start = track.positions[0, FIT_JOINTS.index("pelvis")]
        rig.location.x += start[0] - pelvis[0]
        rig.location.y += start[1] - pelvis[1]
        bpy.context.view_layer.update()
        bpy.ops.wm.save_as_mainfile(filepath=str(out), copy=True)
    finally:
        addon_utils.disable("rigify", default_set=True)  # a process exiting with Rigify's classes registered hangs


# --------------------------------------------------------------------------- #
# The picture
# --------------------------------------------------------------------------- #
def render_frames(bpy, blend: Path, capture, camera: str, frames: list[int], tmp: Path) -> list[np.ndarray]:
    """RGBA renders (half the camera's resolution) of the character in ``blend`` from the capture's camera."""
    import cv2

    from addon.blender import scene_io

    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False)
    scene = bpy.context.scene
    for o in scene.objects:
        o.hide_render = o.name != CHARACTER  # Rigify's widget shapes are meshes too
    cam = scene_io.new_camera_object(scene, capture.camera(camera))
    scene.camera = cam
    scene_io.use_camera_resolution(scene, cam)
    scene.render.resolution_percentage = 50
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.display.render_aa = "8"
    shading = scene.display.shading
    shading.light, shading.color_type, shading.single_color = "STUDIO", "SINGLE", COLOUR
    shading.show_cavity = True
    renders = []
    for f in frames:
        scene.frame_set(f)
        scene.render.filepath = str(tmp / f"render_{f:06d}.png")
        bpy.ops.render.render(write_still=True)
        bgra = cv2.imread(scene.render.filepath, cv2.IMREAD_UNCHANGED)
        renders.append(cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA))
    return renders


def compose(capture, camera: str, player: int, frames: list[int], renders: list[np.ndarray]) -> np.ndarray:
    """Per frame the footage and the render over the dimmed footage, cropped around the person and the character."""
    import cv2

    h, w = renders[0].shape[:2]
    footage = [cv2.resize(capture.read_footage(camera, f), (w, h), interpolation=cv2.INTER_AREA) for f in frames]
    masks = [cv2.resize((capture.read_mask(camera, f) == player).astype(np.uint8), (w, h)) > 0 for f in frames]
    ys, xs = np.nonzero(np.any(masks, axis=0) | np.any([r[..., 3] > 0 for r in renders], axis=0))
    pad = int(0.04 * h)
    y0, y1, x0, x1 = max(ys.min() - pad, 0), min(ys.max() + pad, h), max(xs.min() - pad, 0), min(xs.max() + pad, w)
    size = (int(round(PANEL_HEIGHT * (x1 - x0) / (y1 - y0))), PANEL_HEIGHT)
    panels = []
    for f, mask, render in zip(frames, masks, renders):  # how well the character covers the person, in numbers
        drawn = render[..., 3] > 127
        print(f"frame {f}: IoU of the character's render and the person's mask "
              f"{(mask & drawn).sum() / (mask | drawn).sum():.2f}")
    gap = np.full((PANEL_HEIGHT, 6, 3), 255, np.uint8)
    for f, image, render in zip(frames, footage, renders):
        alpha = render[..., 3:].astype(np.float32) / 255.0
        over = (alpha * render[..., :3] + (1.0 - alpha) * 0.35 * image).astype(np.uint8)
        left, right = (cv2.resize(np.ascontiguousarray(p[y0:y1, x0:x1]), size, interpolation=cv2.INTER_AREA)
                       for p in (image, over))
        cv2.putText(left, f"{camera} frame {f}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        panels += [left, right, gap]
    return np.hstack(panels[:-1])


def write_png(path: Path, rgb: np.ndarray) -> int:
    """A 256-colour PNG (the README's picture stays small), written atomically; returns its size in bytes."""
    from PIL import Image

    from addon.core.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Image.fromarray(rgb).quantize(256, method=Image.Quantize.MEDIANCUT).save(tmp, format="PNG", optimize=True)
    return path.stat().st_size


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reuse", type=Path, help="a folder with capture/ and result.json of the real recording")
    parser.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "readme_picture")
    # frames whose fitted arms are right in 3D too (at 30 and 50 an arm is raised in the fit, down in the footage)
    parser.add_argument("--frames", default="20,35,85")
    parser.add_argument("--camera", default="cam01")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "retarget.png")
    args = parser.parse_args(argv)
    frames = [int(f) for f in args.frames.split(",")]
    capture_path, result_path = fitted_capture(args.work, args.reuse)

    from addon.core.capture.format import Capture
    from addon.core.results.joints import read_joints

    player = next(iter(read_joints(result_path).players))
    args.work.mkdir(parents=True, exist_ok=True)
    target, retargeted = args.work / "character.blend", args.work / "character_retargeted.blend"

    from addon.blender_env import import_bpy

    bpy = import_bpy()
    from addon import blender as layer

    print("character: Rigify rig from the human metarig, MakeHuman body", flush=True)
    build_character(bpy, result_path, player, target)
    print("retarget", flush=True)
    done = subprocess.run([sys.executable, "-m", "addon.cli", "retarget", str(result_path), "--target", str(target),
                           "--armature", RIG, "--player", player, "--out", str(retargeted)],
                          cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"retarget failed: {done.stderr.strip()}")
    print(done.stdout.strip(), flush=True)
    layer.register()  # the cameras carry the add-on's properties
    try:
        with Capture.open(capture_path) as capture, tempfile.TemporaryDirectory() as tmp:
            renders = render_frames(bpy, retargeted, capture, args.camera, frames, Path(tmp))
            picture = compose(capture, args.camera, int(player), frames, renders)
    finally:
        layer.unregister()
    size = write_png(args.out, picture)
    print(f"wrote {args.out}: {picture.shape[1]}x{picture.shape[0]}, {size // 1024} KB")
    return 0


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (print(exc.code, file=sys.stderr) or 1)
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    # bpy's exit can hang in its static destructors (tests/conftest.py measured it; so did this script, after
    # Rigify): everything is written, so leave without them
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
