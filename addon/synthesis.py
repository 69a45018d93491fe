"""Synthetic broadcast-like captures with ground truth, rendered by Blender: a test capture from any BVH clip.

A capture folder per ``capture-format.md`` (masks, colour footage,
capture.json with optionally loosened calibration) plus ``gt.json`` and
``truth_cameras.json``. Every player is a body unlike the database's: the
clip's own skeleton with its segments lengthened or shortened independently
(thigh, shin, upper arm, forearm, torso, shoulders, +-12 %), scaled, and a
build of its own (thicker or thinner, inflated 5-25 mm like clothing); the
template is bound to that skeleton and the truth is that skeleton's joints, as
CMU places them. Motion comes from BVH clips that the database used to fit it
should not contain.

    .venv/bin/python -m bench.generate OUT --clip data/mocap/cmu_mb/09_01.bvh --cameras 3 --frames 60
    .venv/bin/python -m addon.cli synthesise OUT --clip ...          (the same from the add-on's command line)

The demo, the benchmark and the tests use it; it ships with the add-on (a user can render a capture of any BVH).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .core.bvh import load_clip
from .core.camera import Camera, look_at
from .core.capture import UNKNOWN_LABEL, Capture, Player
from .core.joints import JointsFile, PlayerTrack, write_joints
from .core.skeleton import CMU_SKELETON
from .core.template import Template, load_template

# clip paths in a spec may be relative to the add-on's root (the repository, or the installed extension)
ROOT = Path(__file__).resolve().parent.parent

PLAYER_HEIGHT_M = 1.8


@dataclass
class PlayerSpec:
    id: int
    clip: str
    start_xy: tuple[float, float] = (-14.0, -15.0)
    heading_deg: float = 0.0
    start_time: float = 0.0
    shirt: tuple[float, float, float] = (0.15, 0.25, 0.75)
    shorts: tuple[float, float, float] = (0.05, 0.05, 0.25)
    # the body: segment factors on the clip's own skeleton, build (width across the bones, inflation in metres);
    # None draws them from the capture's seed
    proportions: dict | None = None
    width: float | None = None
    inflate_m: float | None = None


# which capture-format segments each proportion factor lengthens (both sides)
PROPORTIONS = {"thigh": ("l_knee", "r_knee"), "shin": ("l_ankle", "r_ankle"), "upper_arm": ("l_elbow", "r_elbow"),
               "forearm": ("l_wrist", "r_wrist"), "torso": ("thorax",), "shoulders": ("l_shoulder", "r_shoulder")}
PROPORTION_SPREAD = 0.12


@dataclass
class CaptureSpec:
    players: list[PlayerSpec]
    n_frames: int = 60
    fps: float = 25.0
    n_cameras: int = 3
    seed: int = 0
    width: int = 1920
    height: int = 1080
    player_height_px: float = 110.0
    calibration_noise: bool = False
    mask_noise: bool = False
    footage: str | None = "video"  # "video", "images" or None
    leave_frame_camera: int | None = None  # this camera's view is narrowed so the player walks out of it
    body_scale: float = 1.04
    inflate_m: float = 0.017  # used where a player's own inflation is not drawn (vary_bodies False)
    vary_bodies: bool = True  # per-segment proportions and builds per player (False: the clip's skeleton as it is)
    extra: dict = field(default_factory=dict)


def player_body(spec: CaptureSpec, player: PlayerSpec, rng: np.random.Generator) -> dict:
    """The player's body: segment factors, overall scale, width and inflation (drawn unless the spec sets them)."""
    if not spec.vary_bodies:
        return {"proportions": {k: 1.0 for k in PROPORTIONS}, "scale": spec.body_scale, "width": 1.0,
                "inflate_m": spec.inflate_m}
    proportions = player.proportions or {k: float(1.0 + rng.uniform(-PROPORTION_SPREAD, PROPORTION_SPREAD))
                                         for k in PROPORTIONS}
    width = player.width if player.width is not None else float(rng.uniform(0.94, 1.08))
    inflate = player.inflate_m if player.inflate_m is not None else float(rng.uniform(0.005, 0.025))
    return {"proportions": proportions, "scale": spec.body_scale, "width": width, "inflate_m": inflate}


def subject_clip(clip, body: dict):
    """The clip on the player's skeleton: its own segment lengths times the body's factors and scale."""
    from .core.bvh import reproportioned, segment_lengths
    from .core.skeleton import FIT_JOINTS

    lengths = segment_lengths(clip.rest_offsets) * body["scale"]
    for name, segments in PROPORTIONS.items():
        for seg in segments:
            lengths[FIT_JOINTS.index(seg)] *= body["proportions"][name]
    return reproportioned(clip, lengths)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    face = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def broadcast_rig(spec: CaptureSpec, centre: np.ndarray, rng: np.random.Generator, travel: float) -> list[Camera]:
    """Cameras behind the near touchline (y = -34), 40-60 m from the action, 10-16 m high, wide baselines."""
    azimuths = {1: [-90.0], 2: [-125.0, -60.0], 3: [-140.0, -92.0, -45.0]}.get(spec.n_cameras)
    if azimuths is None:
        azimuths = list(np.linspace(-145.0, -40.0, spec.n_cameras))
    names = {1: ["cam_centre"], 2: ["cam_left", "cam_right"], 3: ["cam_left", "cam_centre", "cam_right"]}.get(
        spec.n_cameras, [f"cam_{i + 1}" for i in range(spec.n_cameras)])
    cameras = []
    for k, (az, name) in enumerate(zip(azimuths, names)):
        az = np.radians(az + rng.uniform(-6, 6))
        distance = rng.uniform(42, 58)
        height = rng.uniform(10, 16)
        ground = np.sqrt(distance ** 2 - height ** 2)
        position = centre + np.array([ground * np.cos(az), ground * np.sin(az), height])
        focal = spec.player_height_px * distance / PLAYER_HEIGHT_M
        target = centre + [0.0, 0.0, 1.0]
        if spec.leave_frame_camera == k and travel > 0.5:
            # narrow the view so its half-width covers 40 % of the player's travel, centred on the start
            focal = (spec.width / 2) * distance / (0.4 * travel)
        cameras.append(look_at(name, position, target, spec.width, spec.height, focal))
    return cameras


def loosen(camera: Camera, rng: np.random.Generator, action: np.ndarray) -> tuple[Camera, dict]:
    """A calibration as loose as a broadcast one, fitted to pitch lines.

    The camera is turned by ~0.5 degrees about each axis, its focal length
    scaled by ~1.5 % and its principal point moved by a few pixels; then its
    centre is solved again so that the pitch around the action (Z = 0, 40 x 30 m)
    projects as close as possible to where the true camera sees it, as a
    calibration from pitch lines would deliver (the model of the shared sample).
    """
    from scipy.optimize import least_squares

    rot_deg = rng.normal(0.0, 0.35, 3)
    focal_scale = 1.0 + rng.normal(0.0, 0.015)
    pp_shift = rng.uniform(-3.0, 3.0, 2)
    R = Rotation.from_euler("xyz", rot_deg, degrees=True).as_matrix() @ camera.R
    K = camera.K.copy()
    K[0, 0] *= focal_scale
    K[1, 1] *= focal_scale
    K[:2, 2] += pp_shift
    gx, gy = np.meshgrid(np.linspace(-20, 20, 9), np.linspace(-15, 15, 7))
    pitch = np.c_[gx.ravel() + action[0], gy.ravel() + action[1], np.zeros(gx.size)]
    target = camera.project(pitch)

    def residual(centre):
        return (Camera(camera.name, camera.width, camera.height, K, camera.dist, R, -R @ centre).project(pitch) - target).ravel()

    centre = least_squares(residual, camera.centre).x
    noisy = Camera(camera.name, camera.width, camera.height, K, camera.dist, R, -R @ centre)
    rms = float(np.sqrt(np.mean(residual(centre) ** 2) * 2))
    return noisy, {"rot_deg_xyz": rot_deg.round(4).tolist(), "focal_scale": round(float(focal_scale), 6),
                   "pp_shift_px": pp_shift.round(4).tolist(), "centre_shift_m": np.round(centre - camera.centre, 4).tolist(),
                   "pitch_reproj_rms_px": round(rms, 3), "model": "image-consistent (centre re-fitted to the pitch)"}


def part_colours(template: Template, player: PlayerSpec) -> np.ndarray:
    """Per-vertex kit colours by the dominant bone: shirt, shorts, socks, boots, skin."""
    skin_c, socks, boots = (0.85, 0.62, 0.5), (0.9, 0.9, 0.9), (0.08, 0.08, 0.08)
    by_bone = {"Hips": player.shorts, "LHipJoint": player.shorts, "RHipJoint": player.shorts,
               "LeftUpLeg": player.shorts, "RightUpLeg": player.shorts, "LeftLeg": socks, "RightLeg": socks,
               "LeftFoot": boots, "RightFoot": boots, "LeftToeBase": boots, "RightToeBase": boots,
               "LowerBack": player.shirt, "Spine": player.shirt, "Spine1": player.shirt,
               "LeftShoulder": player.shirt, "RightShoulder": player.shirt, "LeftArm": player.shirt, "RightArm": player.shirt}
    dominant = np.argmax(template.weights, axis=1)
    table = np.array([by_bone.get(name, skin_c) for name in CMU_SKELETON.joints])
    return table[dominant]


def grass(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    stripes = ((np.arange(width)[None, :] + 0.35 * np.arange(height)[:, None]) // 90 % 2).astype(np.float32)
    base = np.stack([38 + 8 * stripes, 105 + 20 * stripes, 36 + 6 * stripes], axis=-1)
    noise = rng.normal(0, 3, (height, width, 1)).astype(np.float32)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def _crop_projection(camera: Camera, x0: int, y0: int, w: int, h: int):
    from .blender.engine import opencv_to_gl_projection

    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return opencv_to_gl_projection(K, camera.R, camera.t, w, h, near=1.0, far=500.0)


def _mask_noise(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2

    out = labels.copy()
    kernel = np.ones((3, 3), np.uint8)
    for pid in [p for p in np.unique(labels) if p not in (0, UNKNOWN_LABEL)]:
        mine = (labels == pid).astype(np.uint8)
        roll = rng.random()
        if roll < 0.2:
            eroded = cv2.erode(mine, kernel) > 0
            out[(mine > 0) & ~eroded] = 0
        elif roll < 0.4:
            grown = cv2.dilate(mine, kernel) > 0
            out[grown & (labels == 0)] = pid
    if rng.random() < 1 / 6:  # specks of unknown foreground near, never on, a player
        ys, xs = np.nonzero(labels)
        if len(xs):
            for _ in range(rng.integers(1, 4)):
                cx = int(np.clip(rng.integers(xs.min() - 30, xs.max() + 30), 2, labels.shape[1] - 4))
                cy = int(np.clip(rng.integers(ys.min() - 10, ys.max() + 10), 2, labels.shape[0] - 4))
                size = int(rng.integers(2, 4))
                patch = out[cy:cy + size, cx:cx + size]
                patch[patch == 0] = UNKNOWN_LABEL
    return out


def generate_capture(spec: CaptureSpec, out: str | os.PathLike, progress=None) -> Path:
    """Render ``spec`` into the capture folder ``out`` (replaced if it exists). Returns its path."""
    import cv2

    from .blender.engine import Engine, SceneRenderer

    from .core.skeleton import cmu_to_fit
    from .core.template import bind_to_skeleton, inflated, skin_bound

    out = Path(out)
    rng = np.random.default_rng(spec.seed)
    template = load_template()
    tracks = []
    bodies = {}
    for player in spec.players:
        clip = load_clip(ROOT / player.clip if not Path(player.clip).is_absolute() else player.clip, spec.fps,
                         start_time=player.start_time)
        body_spec = player_body(spec, player, rng)
        clip = subject_clip(clip, body_spec)
        body = inflated(template, body_spec["inflate_m"])
        n = min(spec.n_frames, clip.n_frames)
        turn = Rotation.from_euler("z", player.heading_deg, degrees=True).as_matrix()
        p0 = clip.positions[0, 0] * [1.0, 1.0, 0.0]
        joints = (clip.positions[:n] - p0) @ turn.T + [player.start_xy[0], player.start_xy[1], 0.0]
        rotations = turn @ clip.global_rotations[:n]
        bound = bind_to_skeleton(body, joints, rotations, clip.rest_offsets)
        # ground contact: the median over frames of the body's lowest point sits on the pitch
        low = body.vertices[:, 2] < body.vertices[:, 2].min() + 0.2
        sub = Template(body.vertices[low], np.zeros((0, 3), np.int32), body.weights[low], body.heads, body.tails,
                       body.rolls, body.connected)
        lowest = skin_bound(sub, *bound, width=body_spec["width"])[:, :, 2].min(axis=1)
        drop = np.array([0.0, 0.0, np.median(lowest)])
        rot, scales, heads = bound
        tracks.append((player, (rot, scales, heads - drop), cmu_to_fit(joints - drop), body_spec))
        bodies[player.id] = body
    n_frames = min(len(t[2]) for t in tracks)
    first_path = tracks[0][2][:n_frames, 0]
    centre = np.median(first_path, axis=0) * [1.0, 1.0, 0.0]
    travel = float(np.linalg.norm(first_path[-1, :2] - first_path[0, :2]))
    truth = broadcast_rig(spec, centre, rng, travel)
    if spec.leave_frame_camera is not None:  # that camera looks at the start, so the player walks out
        k = spec.leave_frame_camera
        truth[k] = look_at(truth[k].name, truth[k].centre, first_path[0] * [1, 1, 0] + [0, 0, 1], spec.width,
                           spec.height, truth[k].K[0, 0])
    loose = [loosen(c, rng, centre) if spec.calibration_noise else (c, None) for c in truth]

    staging = out.with_name(f".{out.name}.partial")
    if staging.exists():
        shutil.rmtree(staging)
    players = [Player(p.id, f"player_{p.id}") for p in spec.players]
    capture = Capture.create(staging, spec.fps, 1, n_frames, [c for c, _ in loose], players,
                             extra={"generator": "spacetime-pose bench.generate", **spec.extra})
    engines = {pid: Engine(body, 64) for pid, body in bodies.items()}
    renderer = SceneRenderer()
    triangles = template.triangles
    colours = [np.c_[part_colours(template, p), np.ones(len(template.vertices))] for p, *_ in tracks]
    backgrounds = [grass(spec.width, spec.height, rng) for _ in truth]
    writers = {}
    if spec.footage == "video":
        (staging / "footage").mkdir()
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        writers = {c.name: cv2.VideoWriter(str(staging / "footage" / f"{c.name}.mp4"), fourcc, spec.fps,
                                           (spec.width, spec.height)) for c in truth}
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    try:
        for f in range(n_frames):
            meshes = []
            for (player, (rot, scales, heads), _joints, body_spec), colour in zip(tracks, colours):
                vertices = engines[player.id].posed_vertices(rot[f], heads[f], scales[f], body_spec["width"]).astype(np.float64)
                shade = 0.45 + 0.55 * np.clip(vertex_normals(vertices, triangles) @ light, 0, 1)
                lit = colour.copy()
                lit[:, :3] *= shade[:, None]
                label = np.c_[np.full((len(vertices), 1), player.id / 255.0), np.zeros((len(vertices), 2)), np.ones((len(vertices), 1))]
                meshes.append((vertices, lit, label))
            for k, cam in enumerate(truth):
                labels = np.zeros((spec.height, spec.width), np.uint16)
                frame_rgb = backgrounds[k].copy()
                uv, z = cam.project_with_depth(np.concatenate([m[0] for m in meshes]))
                uv = uv[z > 0]
                x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 3 if len(uv) else (0, 0)
                x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 3 if len(uv) else (-1, -1)
                x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, spec.width - 1), min(y1, spec.height - 1)
                if x1 > x0 and y1 > y0:
                    w, h = x1 - x0 + 1, y1 - y0 + 1
                    proj = _crop_projection(cam, x0, y0, w, h)
                    lab = renderer.render([(m[0], triangles, m[2]) for m in meshes], proj, w, h)
                    rgba = renderer.render([(m[0], triangles, m[1]) for m in meshes], proj, w, h)
                    ids = np.rint(lab[..., 0].astype(np.float32)).astype(np.uint16)
                    ids[lab[..., 3] == 0] = 0
                    labels[y0:y1 + 1, x0:x1 + 1] = ids
                    covered = rgba[..., 3] > 0
                    region = frame_rgb[y0:y1 + 1, x0:x1 + 1]
                    region[covered] = rgba[..., :3][covered]
                if spec.mask_noise:
                    labels = _mask_noise(labels, rng)
                capture.write_mask(cam.name, f + 1, labels)
                if spec.footage == "video":
                    writers[cam.name].write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
                elif spec.footage == "images":
                    capture.write_footage_image(cam.name, f + 1, frame_rgb)
            if progress:
                progress(f + 1, n_frames)
    finally:
        for wr in writers.values():
            wr.release()
        renderer.free()
        for engine in engines.values():
            engine.close()
    gt = JointsFile({str(p.id): PlayerTrack(np.arange(1, n_frames + 1), joints[:n_frames]) for p, _b, joints, _s in tracks},
                    extra={"note": "truth of a synthetic capture made by bench.generate: the joints of each player's "
                                   "own skeleton, as CMU places them",
                           "bodies": {str(p.id): body_spec for p, _b, _j, body_spec in tracks}})
    write_joints(staging / "gt.json", gt)
    truth_doc = {"format": "spacetime-truth-cameras/1", "note": "exact cameras used for rendering (capture.json holds the loose ones)",
                 "cameras": [{**c.to_dict(), **({"calibration_noise": noise} if noise else {})} for c, (_l, noise) in zip(truth, loose)]}
    (staging / "truth_cameras.json").write_text(json.dumps(truth_doc, indent=1))
    Capture.open(staging)  # the reader must accept what was written
    if out.exists():
        shutil.rmtree(out)
    os.replace(staging, out)
    return out


def main(argv=None) -> int:
    from .core.progress import TextProgress

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--clip", default="data/mocap/cmu_mb/09_01.bvh")
    parser.add_argument("--second-clip", default=None, help="a second player crossing (occlusion)")
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noisy", action="store_true", help="loose calibration and mask noise")
    parser.add_argument("--footage", choices=["video", "images", "none"], default="video")
    args = parser.parse_args(argv)
    players = [PlayerSpec(1, args.clip, heading_deg=20.0)]
    if args.second_clip:
        players.append(PlayerSpec(2, args.second_clip, start_xy=(-10.0, -19.0), heading_deg=160.0,
                                  shirt=(0.8, 0.15, 0.1), shorts=(0.95, 0.95, 0.95)))
    spec = CaptureSpec(players, n_frames=args.frames, n_cameras=args.cameras, seed=args.seed,
                       calibration_noise=args.noisy, mask_noise=args.noisy,
                       footage=None if args.footage == "none" else args.footage)
    path = generate_capture(spec, args.out, progress=TextProgress(f"rendering {args.out.name}"))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
