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

``lab_spec`` (``--preset lab``) makes a capture like ``../shared/samples/real_lab_4cam`` instead: four portrait
1088x1920 cameras 2.1-3 m from the person with the lab's lens distortion (k1 -0.047, k2 0.137), 60 fps, the person on
a platform 6 cm above Z = 0 (the truth raised with it), an indoor floor with mats, walls, furniture and boxes and a
contact shadow in the footage (never in the masks), a second person (id 2) in the background of a view, and one
camera close enough that the frame's border cuts the feet. Distorted cameras are rendered as pinhole cameras on a
larger canvas and warped into the lens (``pinhole_canvas``), footage bilinearly, masks by nearest neighbour.

    .venv/bin/python -m bench.generate OUT --preset lab --frames 60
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

from .core.database.bvh import load_clip
from .core.capture.camera import Camera, look_at
from .core.capture.format import UNKNOWN_LABEL, Capture, Player
from .core.results.joints import JointsFile, PlayerTrack, write_joints
from .core.skeleton import CMU_SKELETON
from .core.database.template import Template, load_template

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
    on_platform: bool = True  # stands on the capture's platform (when it has one) rather than on Z = 0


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
    # -- the lab-like scene (issue 21; see lab_spec). The defaults keep the broadcast capture as it always rendered.
    scene: str = "broadcast"  # "broadcast": a touchline rig over grass; "lab": close cameras round a platform, indoors
    distortion: tuple | None = None  # (k1, k2, p1, p2, k3) of every camera; rendered pinhole, then warped into it
    camera_distance_m: tuple[float, float] = (2.4, 3.0)  # lab: horizontal distance of the cameras from the action
    camera_height_m: tuple[float, float] = (1.7, 2.1)  # lab: camera heights above Z = 0
    focal_px: float | None = None  # lab: focal length (None: LAB_FOCAL_PX, the real lab's)
    platform_height_m: float = 0.0  # players standing on the platform are this high above the calibration's Z = 0
    clutter: bool = False  # lab: furniture and boxes in the footage, never in the masks
    frame_cut_camera: int | None = None  # lab: this camera stands closer, so the frame's border cuts the person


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
    from .core.database.bvh import reproportioned, segment_lengths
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


# --------------------------------------------------------------------------- #
# The lab-like scene (issue 21): what a motion-analysis lab's footage has and a broadcast's has not
# --------------------------------------------------------------------------- #
# Azimuths (degrees about the action) of the real lab's four cameras (../shared/samples/real_lab_4cam, Calib.qca.txt)
LAB_AZIMUTHS = {1: [-52.0], 2: [-52.0, 145.0], 3: [-52.0, 40.0, 160.0], 4: [-52.0, 15.0, 145.0, -159.0]}
LAB_FOCAL_PX = 1680.0  # the lab's 107 600 / 64 px: 9.3 mm lenses on portrait 1088 x 1920 sensors
LAB_DISTORTION = (-0.047, 0.137, 0.0006, 0.0004, 0.0)  # the mean of the lab's Qualisys calibration (k1, k2, p1, p2, k3)
# where the second person stands: in the background of one or two views (the lens sees 36 degrees across), off the line
# of sight to the first person, more than 1.5 m from every camera (checked in tests/test_synthesis_lab.py)
LAB_BACKGROUND_XY = (2.4, -3.6)
LAB_ROOM_HALF_M = 5.0
LAB_LIGHT = np.array([0.25, -0.35, 0.9]) / np.linalg.norm([0.25, -0.35, 0.9])


# Furniture and boxes: name, polar position about the action (azimuth degrees, metres), base height, size, yaw, colour.
# The azimuths lie between the lab's cameras, so that they stand beside or behind the person in the footage.
_BROWN, _CARDBOARD = (0.6, 0.44, 0.27), (0.68, 0.52, 0.33)
LAB_CLUTTER = [
    ("box", -105, 2.4, 0.0, (0.6, 0.45, 0.45), 12.0, _BROWN),
    ("box on box", -105, 2.4, 0.45, (0.45, 0.4, 0.35), 30.0, _CARDBOARD),
    ("box", -95, 3.4, 0.0, (0.5, 0.5, 0.6), -8.0, _BROWN),
    ("table top", 80, 2.7, 0.72, (1.2, 0.6, 0.04), 80.0, (0.55, 0.38, 0.22)),
    ("box on the table", 80, 2.7, 0.76, (0.35, 0.3, 0.25), 70.0, _BROWN),
    ("chair seat", -20, 2.5, 0.42, (0.45, 0.45, 0.05), 25.0, (0.15, 0.15, 0.18)),
    ("chair back", -17, 2.7, 0.42, (0.45, 0.05, 0.45), 115.0, (0.15, 0.15, 0.18)),
    ("cabinet", 172, 4.3, 0.0, (0.9, 0.45, 1.9), 82.0, (0.3, 0.38, 0.5)),
    ("boxes", 35, 4.4, 0.0, (0.7, 0.7, 0.9), 45.0, _BROWN),
    ("box on boxes", 35, 4.4, 0.9, (0.5, 0.5, 0.4), 60.0, _CARDBOARD),
    ("bench", -140, 4.3, 0.0, (1.4, 0.5, 1.0), 40.0, (0.4, 0.4, 0.38)),
]


def lab_clutter_xy(centre, azimuth_deg: float, radius: float) -> np.ndarray:
    return np.asarray(centre, dtype=np.float64)[:2] + radius * np.array([np.cos(np.radians(azimuth_deg)),
                                                                         np.sin(np.radians(azimuth_deg))])


def lab_spec(clip: str = "data/mocap/cmu_mb/02_04.bvh", second_clip: str | None = "data/mocap/cmu_mb/02_10.bvh",
             n_frames: int = 60, fps: float = 60.0, n_cameras: int = 4, seed: int = 0, start_time: float = 2.2,
             **overrides) -> CaptureSpec:
    """A capture like ``real_lab_4cam``: four portrait 1088 x 1920 cameras 2.4-3 m from a platform 6 cm high, the
    lab's lens distortion, 60 fps, an indoor floor with mats, furniture and boxes, and a second person (id 2) in the
    background. The default clip stands balancing after a jump (02_04 from 2.2 s), as the lab's person does."""
    players = [PlayerSpec(1, clip, start_xy=(0.0, 0.0), heading_deg=20.0, start_time=start_time,
                          shirt=(0.2, 0.3, 0.55), shorts=(0.1, 0.1, 0.12))]
    if second_clip:
        players.append(PlayerSpec(2, second_clip, start_xy=LAB_BACKGROUND_XY, heading_deg=-30.0, on_platform=False,
                                  shirt=(0.7, 0.3, 0.2), shorts=(0.25, 0.25, 0.3)))
    settings = dict(n_frames=n_frames, fps=fps, n_cameras=n_cameras, seed=seed, width=1088, height=1920, scene="lab",
                    distortion=LAB_DISTORTION, platform_height_m=0.06, clutter=True, frame_cut_camera=0)
    settings.update(overrides)
    return CaptureSpec(players, **settings)


def lab_rig(spec: CaptureSpec, centre: np.ndarray, rng: np.random.Generator) -> list[Camera]:
    """Cameras round the action like the lab's: 2.4-3 m away (one at 2.1 m with ``spec.frame_cut_camera``), 1.7-2.1 m
    high, aimed a little off the person; principal points a few pixels off centre; the spec's distortion."""
    azimuths = LAB_AZIMUTHS.get(spec.n_cameras) or list(np.linspace(-180.0, 180.0, spec.n_cameras, endpoint=False))
    focal = spec.focal_px or LAB_FOCAL_PX
    dist = np.asarray(spec.distortion if spec.distortion is not None else np.zeros(5), dtype=np.float64)
    cameras = []
    for k, az in enumerate(azimuths):
        a = np.radians(az + rng.uniform(-5, 5))
        ground = rng.uniform(*spec.camera_distance_m)
        position = centre + np.array([ground * np.cos(a), ground * np.sin(a), rng.uniform(*spec.camera_height_m)])
        target = centre + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2),
                                    0.95 + spec.platform_height_m + rng.uniform(-0.1, 0.1)])
        if k == spec.frame_cut_camera:
            # closer, lower and aimed at the chest: the feet leave the frame's bottom, as in the lab's cam01
            position = centre + np.array([2.1 * np.cos(a), 2.1 * np.sin(a), 1.65])
            target[2] = centre[2] + 1.3 + spec.platform_height_m
        cam = look_at(f"cam{k + 1:02d}", position, target, spec.width, spec.height, focal * (1 + rng.normal(0, 0.004)))
        cam.K[:2, 2] += rng.uniform(-12.0, 12.0, 2)
        cam.dist = dist.copy()
        cameras.append(cam)
    return cameras


def pinhole_canvas(camera: Camera, margin_px: int = 2) -> tuple[Camera, np.ndarray, np.ndarray]:
    """The pinhole camera to render for a distorted ``camera``, and the cv2.remap maps from it into ``camera``.

    Blender draws straight lines straight, so a distorted image is rendered without distortion on a larger canvas
    (same focal length and rotation, every pixel of ``camera`` inside it) and warped: output pixel (u, v) takes the
    canvas pixel of the ray ``camera`` sees there, K undistort(K^-1 (u, v)). ``Camera.project`` of a point then lands
    where the point is drawn."""
    import cv2

    # the map is smooth: exact on a grid of every 8th pixel (Newton's undistortion of two million pixels takes
    # seconds), bilinear between (a few hundredths of a pixel off: tests/test_synthesis_lab.py)
    step = 8
    gy, gx = (np.arange(0, (n - 1) // step * step + 2 * step, step, dtype=np.float64)
              for n in (camera.height, camera.width))
    v, u = np.meshgrid(gy, gx, indexing="ij")
    coarse = camera.undistorted_pixels(np.stack([u, v], axis=-1)).astype(np.float32)
    fy, fx = np.mgrid[0:camera.height, 0:camera.width].astype(np.float32) / step
    uv = np.stack([cv2.remap(coarse[..., i], fx, fy, cv2.INTER_LINEAR) for i in range(2)], axis=-1).astype(np.float64)
    x0, y0 = np.floor(uv.reshape(-1, 2).min(axis=0)).astype(int) - margin_px
    x1, y1 = np.ceil(uv.reshape(-1, 2).max(axis=0)).astype(int) + margin_px
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    canvas = Camera(camera.name, x1 - x0 + 1, y1 - y0 + 1, K, np.zeros(5), camera.R, camera.t)
    return canvas, (uv[..., 0] - x0).astype(np.float32), (uv[..., 1] - y0).astype(np.float32)


def _identity_canvas(camera: Camera) -> tuple[Camera, np.ndarray, np.ndarray]:
    """A pinhole camera is its own canvas (the same remap, no warp)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float32)
    return camera, u, v


def _box(centre_xy, z0: float, size, yaw_deg: float, colour, light: np.ndarray = LAB_LIGHT):
    """A flat-shaded box (vertices, triangles, RGBA colours): four vertices per face so that each face has its shade."""
    sx, sy, sz = np.asarray(size, dtype=np.float64) / 2
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    faces = []  # (normal, 4 corners in box coordinates, counter-clockwise seen from outside)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            u_ax, v_ax = [a for a in range(3) if a != axis]
            corners = []
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[u_ax], p[v_ax] = sign, du, dv
                corners.append(p)
            faces.append((normal, np.array(corners)))
    vertices, colours, triangles = [], [], []
    for k, (normal, corners) in enumerate(faces):
        world = (corners * [sx, sy, sz] + [0.0, 0.0, sz]) @ turn.T + [centre_xy[0], centre_xy[1], z0]
        shade = 0.55 + 0.45 * max(float((turn @ normal) @ light), 0.0)
        vertices.append(world)
        colours.append(np.tile([*(np.asarray(colour) * shade), 1.0], (4, 1)))
        triangles += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
    return np.concatenate(vertices), np.array(triangles, np.int32), np.concatenate(colours)


def _quad(corners, colour):
    """One flat quad (four world corners in order)."""
    return (np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int32),
            np.tile([*colour, 1.0], (4, 1)))


def _merge(parts):
    vertices, triangles, colours, n = [], [], [], 0
    for v, t, c in parts:
        vertices.append(v)
        triangles.append(t + n)
        colours.append(c)
        n += len(v)
    return np.concatenate(vertices), np.concatenate(triangles).astype(np.int32), np.concatenate(colours)


def lab_room(spec: CaptureSpec, centre: np.ndarray, platform_xy: np.ndarray, platform_size: float,
             rng: np.random.Generator):
    """The static scene of a lab (one mesh: vertices, triangles, colours): a tiled floor with two mats, walls with
    panels, a ceiling, the platform, and with ``spec.clutter`` tables, a chair, a cabinet and cardboard boxes."""
    half = LAB_ROOM_HALF_M
    cx, cy = centre[0], centre[1]
    parts = []
    tile = 0.5
    for i in range(int(2 * half / tile)):
        for j in range(int(2 * half / tile)):
            x, y = cx - half + i * tile, cy - half + j * tile
            grey = 0.58 + rng.uniform(-0.03, 0.03)
            parts.append(_quad([[x, y, 0], [x + tile, y, 0], [x + tile, y + tile, 0], [x, y + tile, 0]],
                               (grey * 0.78, grey * 0.76, grey * 0.7)))
    # mats on the floor (a person segmenter takes them for feet; issue 21)
    for (mx, my, w, d, colour) in ((-1.6, 1.3, 1.8, 1.0, (0.12, 0.2, 0.45)), (1.5, -1.9, 1.2, 1.6, (0.16, 0.16, 0.18))):
        x, y = cx + mx, cy + my
        parts.append(_quad([[x, y, 0.004], [x + w, y, 0.004], [x + w, y + d, 0.004], [x, y + d, 0.004]], colour))
    wall_height = 3.3
    walls = [((cx - half, cy - half), (cx + half, cy - half)), ((cx + half, cy - half), (cx + half, cy + half)),
             ((cx + half, cy + half), (cx - half, cy + half)), ((cx - half, cy + half), (cx - half, cy - half))]
    for k, (a, b) in enumerate(walls):
        shade = (0.84, 0.83, 0.79) if k % 2 else (0.76, 0.77, 0.74)
        parts.append(_quad([[*a, 0], [*b, 0], [*b, wall_height], [*a, wall_height]], shade))
        a, b = np.asarray(a), np.asarray(b)
        inward = np.array([centre[0], centre[1]]) - (a + b) / 2
        inward /= np.linalg.norm(inward)
        # a poster, a door and a notice board on every wall
        for f0, f1, z0, z1, colour in ((0.15, 0.3, 1.2, 2.1, (0.55, 0.3, 0.2)), (0.6, 0.85, 0.0, 2.1, (0.45, 0.35, 0.25)),
                                       (0.4, 0.5, 1.4, 1.9, (0.2, 0.4, 0.3))):
            p0, p1 = a + f0 * (b - a) + 0.01 * inward, a + f1 * (b - a) + 0.01 * inward
            parts.append(_quad([[*p0, z0], [*p1, z0], [*p1, z1], [*p0, z1]], colour))
    parts.append(_quad([[cx - half, cy - half, wall_height], [cx - half, cy + half, wall_height],
                        [cx + half, cy + half, wall_height], [cx + half, cy - half, wall_height]], (0.9, 0.9, 0.88)))
    if spec.platform_height_m > 0:
        parts.append(_box(platform_xy, 0.0, (platform_size, platform_size, spec.platform_height_m), 0.0,
                          (0.42, 0.43, 0.47)))
    if spec.clutter:
        for _name, az, r, z0, size, yaw, colour in LAB_CLUTTER:
            parts.append(_box(lab_clutter_xy(centre, az, r), z0, size, yaw, colour))
        # legs of the table and the chair under their tops
        tx, ty = lab_clutter_xy(centre, 80, 2.7)
        c, s = np.cos(np.radians(80.0)), np.sin(np.radians(80.0))
        for lx, ly in ((-0.55, -0.25), (0.55, -0.25), (0.55, 0.25), (-0.55, 0.25)):
            parts.append(_box((tx + c * lx - s * ly, ty + s * lx + c * ly), 0.0, (0.04, 0.04, 0.72), 80.0,
                              (0.45, 0.47, 0.52)))
        parts.append(_box(lab_clutter_xy(centre, -20, 2.5), 0.0, (0.05, 0.05, 0.42), 25.0, (0.45, 0.47, 0.52)))
    return _merge(parts)


def _shadow(vertices: np.ndarray, floor_z: float, light: np.ndarray = LAB_LIGHT) -> np.ndarray:
    """The body flattened onto its floor along the light: a contact shadow, in the footage only."""
    lift = vertices[:, 2] - floor_z
    flat = vertices - lift[:, None] / light[2] * light[None, :]
    flat[:, 2] = floor_z + 0.003
    return flat


def generate_capture(spec: CaptureSpec, out: str | os.PathLike, progress=None) -> Path:
    """Render ``spec`` into the capture folder ``out`` (replaced if it exists). Returns its path."""
    import cv2

    from .blender.engine import Engine, SceneRenderer, opencv_to_gl_projection

    from .core.skeleton import cmu_to_fit
    from .core.database.template import bind_to_skeleton, inflated, skin_bound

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
        if spec.platform_height_m and player.on_platform:  # the platform's top is the floor (truth in world Z too)
            drop[2] -= spec.platform_height_m
        rot, scales, heads = bound
        tracks.append((player, (rot, scales, heads - drop), cmu_to_fit(joints - drop), body_spec))
        bodies[player.id] = body
    n_frames = min(len(t[2]) for t in tracks)
    first_path = tracks[0][2][:n_frames, 0]
    centre = np.median(first_path, axis=0) * [1.0, 1.0, 0.0]
    travel = float(np.linalg.norm(first_path[-1, :2] - first_path[0, :2]))
    lab = spec.scene == "lab"
    if spec.scene not in ("broadcast", "lab"):
        raise ValueError(f"unknown scene {spec.scene!r} (broadcast or lab)")
    truth = lab_rig(spec, centre, rng) if lab else broadcast_rig(spec, centre, rng, travel)
    if spec.distortion is not None and not lab:
        for cam in truth:
            cam.dist = np.asarray(spec.distortion, dtype=np.float64).copy()
    if spec.leave_frame_camera is not None and not lab:  # that camera looks at the start, so the player walks out
        k = spec.leave_frame_camera
        truth[k] = look_at(truth[k].name, truth[k].centre, first_path[0] * [1, 1, 0] + [0, 0, 1], spec.width,
                           spec.height, truth[k].K[0, 0])
    loose = [loosen(c, rng, centre) if spec.calibration_noise else (c, None) for c in truth]

    staging = out.with_name(f".{out.name}.partial")
    if staging.exists():
        shutil.rmtree(staging)
    players = [Player(p.id, f"player_{p.id}") for p in spec.players]
    capture = Capture.create(staging, spec.fps, 1, n_frames, [c for c, _ in loose], players,
                             extra={"generator": "spacetime-pose bench.generate", **spec.extra,
                                    **({"scene": {"name": "lab", "platform_height_m": spec.platform_height_m,
                                                  "clutter": spec.clutter}} if lab else {})})
    engines = {pid: Engine(body, 64) for pid, body in bodies.items()}
    renderer = SceneRenderer()
    triangles = template.triangles
    colours = [np.c_[part_colours(template, p), np.ones(len(template.vertices))] for p, *_ in tracks]
    full_frame = lab or spec.distortion is not None
    if lab:
        # the lab's own random draws come from a stream of their own, after the broadcast ones
        lab_rng = np.random.default_rng([spec.seed, 21])
        on = [t[2][:n_frames] for t in tracks if t[0].on_platform]
        path = np.concatenate(on)[:, :, :2].reshape(-1, 2) if on else centre[None, :2]
        platform_xy = (path.min(axis=0) + path.max(axis=0)) / 2
        platform_size = max(1.2, float(np.ptp(path, axis=0).max()) + 0.9)
        room = lab_room(spec, centre, platform_xy, platform_size, lab_rng)
        # the room is drawn into the label image as background: it hides what stands behind it, never labels
        room_labels = np.c_[np.zeros((len(room[0]), 3)), np.ones(len(room[0]))]
        floors = {p.id: (spec.platform_height_m if p.on_platform else 0.0) for p in spec.players}
        # sensor noise, fixed per camera (a real camera's is not, but the static part is what background models see)
        backgrounds = [np.clip(lab_rng.normal(0, 2.5, (spec.height, spec.width, 1)), -8, 8).astype(np.int16)
                       for _ in truth]
    else:
        backgrounds = [grass(spec.width, spec.height, rng) for _ in truth]
    canvases = [pinhole_canvas(c) if c.has_distortion else _identity_canvas(c) for c in truth] if full_frame else []
    writers = {}
    if spec.footage == "video":
        (staging / "footage").mkdir()
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        writers = {c.name: cv2.VideoWriter(str(staging / "footage" / f"{c.name}.mp4"), fourcc, spec.fps,
                                           (spec.width, spec.height)) for c in truth}
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])

    def write_frame(camera: str, frame: int, labels: np.ndarray, frame_rgb: np.ndarray) -> None:
        """One camera-frame's mask (with the segmenter-like noise when asked) and footage."""
        if spec.mask_noise:
            labels = _mask_noise(labels, rng)
        capture.write_mask(camera, frame, labels)
        if spec.footage == "video":
            writers[camera].write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
        elif spec.footage == "images":
            capture.write_footage_image(camera, frame, frame_rgb)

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
            if full_frame:
                for k, cam in enumerate(truth):
                    canvas, map_x, map_y = canvases[k]
                    proj = opencv_to_gl_projection(canvas.K, canvas.R, canvas.t, canvas.width, canvas.height,
                                                   near=0.05, far=500.0)
                    colour_meshes = [(m[0], triangles, m[1]) for m in meshes]
                    label_meshes = [(m[0], triangles, m[2]) for m in meshes]
                    if lab:
                        shadows = [(_shadow(m[0], floors[p.id]), triangles,
                                    np.tile([0.3, 0.29, 0.27, 1.0], (len(m[0]), 1)))
                                   for (p, *_rest), m in zip(tracks, meshes)]
                        colour_meshes = [room] + shadows + colour_meshes
                        label_meshes = [(room[0], room[1], room_labels)] + label_meshes
                    lab_img = renderer.render(label_meshes, proj, canvas.width, canvas.height)
                    rgba = renderer.render(colour_meshes, proj, canvas.width, canvas.height)
                    ids = np.rint(lab_img[..., 0].astype(np.float32)).astype(np.uint16)
                    ids[lab_img[..., 3] == 0] = 0
                    # labels by nearest neighbour (no blended ids at the edges), footage bilinear
                    labels = cv2.remap(ids, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
                    warped = cv2.remap(rgba, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                    if lab:
                        frame_rgb = np.clip(warped[..., :3].astype(np.int16) + backgrounds[k], 0, 255).astype(np.uint8)
                    else:
                        frame_rgb = backgrounds[k].copy()
                        covered = warped[..., 3] > 127
                        frame_rgb[covered] = warped[..., :3][covered]
                    write_frame(cam.name, f + 1, labels, frame_rgb)
                if progress:
                    progress(f + 1, n_frames)
                continue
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
                write_frame(cam.name, f + 1, labels, frame_rgb)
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
    parser.add_argument("--preset", choices=["broadcast", "lab"], default="broadcast",
                        help="broadcast: a touchline rig over grass (default); lab: like real_lab_4cam (lab_spec)")
    parser.add_argument("--clip", default=None, help="default: 09_01 (broadcast), 02_04 from 2 s (lab)")
    parser.add_argument("--second-clip", default=None,
                        help="broadcast: a second player crossing (occlusion); lab: the person in the background "
                             "(default 02_10; 'none' for nobody)")
    parser.add_argument("--cameras", type=int, default=None, help="default: 3 (broadcast), 4 (lab)")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--fps", type=float, default=None, help="default: 25 (broadcast), 60 (lab)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noisy", action="store_true", help="loose calibration and mask noise")
    parser.add_argument("--footage", choices=["video", "images", "none"], default="video")
    parser.add_argument("--no-distortion", action="store_true", help="lab: pinhole cameras")
    args = parser.parse_args(argv)
    footage = None if args.footage == "none" else args.footage
    if args.preset == "lab":
        second = None if args.second_clip == "none" else (args.second_clip or "data/mocap/cmu_mb/02_10.bvh")
        extra = {"distortion": None} if args.no_distortion else {}
        spec = lab_spec(args.clip or "data/mocap/cmu_mb/02_04.bvh", second, n_frames=args.frames,
                        fps=args.fps or 60.0, n_cameras=args.cameras or 4, seed=args.seed,
                        **({"start_time": 0.0} if args.clip else {}), calibration_noise=args.noisy,
                        mask_noise=args.noisy, footage=footage, **extra)
    else:
        players = [PlayerSpec(1, args.clip or "data/mocap/cmu_mb/09_01.bvh", heading_deg=20.0)]
        if args.second_clip:
            players.append(PlayerSpec(2, args.second_clip, start_xy=(-10.0, -19.0), heading_deg=160.0,
                                      shirt=(0.8, 0.15, 0.1), shorts=(0.95, 0.95, 0.95)))
        spec = CaptureSpec(players, n_frames=args.frames, n_cameras=args.cameras or 3, seed=args.seed,
                           fps=args.fps or 25.0, calibration_noise=args.noisy, mask_noise=args.noisy, footage=footage)
    path = generate_capture(spec, args.out, progress=TextProgress(f"rendering {args.out.name}"))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
