"""Calibration files users already have, read and written as :class:`Camera` lists.

* Pose2Sim / anipose ``calibration.toml``: one table per camera with ``name``,
  ``size`` [w, h], ``matrix`` (K), ``distortions`` (k1, k2, p1, p2),
  ``rotation`` (Rodrigues vector) and ``translation``; an optional
  ``[metadata]`` table is ignored. Translations are in the file's units:
  Pose2Sim writes metres, anipose often millimetres (``units_to_metres``).
* OpenCV ``FileStorage`` YAML or XML (``cv2.FileStorage``): one map per camera,
  keyed by the camera name, holding ``image_width``, ``image_height``,
  ``camera_matrix``, ``distortion_coefficients`` and the extrinsics as ``R``
  (3x3) or ``rvec``, with ``T`` / ``tvec``. A file written by OpenCV's
  single-camera calibration sample (those keys at the top level) reads as one
  camera named after the file.
* Qualisys ``.qca.txt`` (QTM's calibration export, an XML file): ``<cameras>/<camera serial=...>`` with
  ``fov_video`` (the video sensor window), ``intrinsic`` (focal lengths, centre point and distortion in QTM's
  1/64-pixel units) and ``transform`` (the camera's position in millimetres and its orientation in the world).
  QTM's camera looks down its -Z axis with +Y up; the conversion to OpenCV's frame is the same as Pose2Sim's.
  Only video cameras are read (marker-only cameras have no footage).
"""
from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .. import atomic
from .camera import Camera
from ..errors import CaptureError


def _rodrigues_to_matrix(rvec) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64).reshape(3)).as_matrix()


def _matrix_to_rodrigues(R) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def _camera(name, width, height, K, dist, R, t, where) -> Camera:
    try:
        data = {"name": str(name), "width": int(round(float(width))), "height": int(round(float(height))),
                "K": np.asarray(K, dtype=np.float64).tolist(), "dist": np.asarray(dist, dtype=np.float64).ravel().tolist(),
                "R": np.asarray(R, dtype=np.float64).tolist(), "t": np.asarray(t, dtype=np.float64).ravel().tolist()}
    except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: an infinite size, a 400-digit integer
        raise CaptureError(f"{where}: the image size, matrix and distortions must be finite numbers ({exc})") from None
    return Camera.from_dict(data, where=where)


# --------------------------------------------------------------------------- #
# Pose2Sim / anipose TOML
# --------------------------------------------------------------------------- #
def read_toml(path: str | os.PathLike, units_to_metres: float = 1.0) -> list[Camera]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CaptureError(f"calibration file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path} is not valid TOML: {exc}") from None
    cameras = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        where = f"{path}: [{key}]"
        missing = [k for k in ("size", "matrix", "rotation", "translation") if k not in table]
        if missing:
            raise CaptureError(f"{where}: missing {', '.join(missing)}")
        if table.get("fisheye", False):
            raise CaptureError(f"{where}: fisheye calibrations are not supported")
        try:
            width, height = table["size"]
            R = _rodrigues_to_matrix(table["rotation"])
            t = np.asarray(table["translation"], dtype=np.float64) * units_to_metres
        except (TypeError, ValueError, OverflowError) as exc:
            raise CaptureError(f"{where}: malformed size, rotation or translation ({exc})") from None
        cameras.append(_camera(table.get("name", key), width, height, table["matrix"],
                               table.get("distortions", [0.0] * 4), R, t, where))
    if not cameras:
        raise CaptureError(f"{path}: no camera tables found")
    return cameras


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[ " + ", ".join(_toml_value(x) for x in v) + ",]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    f = float(v)
    if not math.isfinite(f):
        raise CaptureError("calibration values must be finite")
    return repr(f)


def write_toml(path: str | os.PathLike, cameras: list[Camera], metres_to_units: float = 1.0) -> None:
    """Pose2Sim's layout (anipose reads it too): distortion k1, k2, p1, p2; k3 must be 0."""
    lines = []
    for cam in cameras:
        if abs(cam.dist[4]) > 0:
            raise CaptureError(f"camera {cam.name!r}: Pose2Sim/anipose TOML has no k3 term; write OpenCV YAML instead")
        lines += [f"[{_toml_key(cam.name)}]",
                  f"name = {_toml_value(cam.name)}",
                  f"size = {_toml_value([float(cam.width), float(cam.height)])}",
                  f"matrix = {_toml_value(cam.K.tolist())}",
                  f"distortions = {_toml_value(cam.dist[:4].tolist())}",
                  f"rotation = {_toml_value(_matrix_to_rodrigues(cam.R).tolist())}",
                  f"translation = {_toml_value((cam.t * metres_to_units).tolist())}",
                  "fisheye = false", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    atomic.write_text(path, "\n".join(lines))


def _toml_key(name: str) -> str:
    return name if name.replace("_", "").replace("-", "").isalnum() else _toml_value(name)


# --------------------------------------------------------------------------- #
# OpenCV FileStorage (YAML / XML)
# --------------------------------------------------------------------------- #
_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsic")
_DIST_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "dist")
_R_KEYS = ("R", "rotation_matrix")
_RVEC_KEYS = ("rvec", "rotation")
_T_KEYS = ("T", "tvec", "t", "translation")


def _node_value(node):
    if node.isNone():
        return None
    if node.isMap() and not node.mat() is None:
        return node.mat()
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())])
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return node.mat()


def _first(node, keys):
    for key in keys:
        child = node.getNode(key)
        if not child.isNone():
            return _node_value(child)
    return None


def _camera_from_node(name, node, where, units_to_metres) -> Camera:
    K = _first(node, _K_KEYS)
    if K is None:
        raise CaptureError(f"{where}: no camera_matrix")
    width = _first(node, ("image_width", "width"))
    height = _first(node, ("image_height", "height"))
    if width is None or height is None:
        size = _first(node, ("image_size", "size"))
        if size is None:
            raise CaptureError(f"{where}: no image_width/image_height")
        width, height = np.asarray(size).ravel()[:2]
    dist = _first(node, _DIST_KEYS)
    R = _first(node, _R_KEYS)
    if R is None:
        rvec = _first(node, _RVEC_KEYS)
        if rvec is None:
            raise CaptureError(f"{where}: no extrinsics (R or rvec); the add-on needs calibrated camera poses")
        R = _rodrigues_to_matrix(np.asarray(rvec).ravel())
    elif np.asarray(R).size == 3:
        R = _rodrigues_to_matrix(np.asarray(R).ravel())
    t = _first(node, _T_KEYS)
    if t is None:
        raise CaptureError(f"{where}: no translation (T or tvec)")
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    return _camera(name, width, height, np.asarray(K).reshape(3, 3), dist, np.asarray(R).reshape(3, 3),
                   np.asarray(t, dtype=np.float64).ravel() * units_to_metres, where)


def read_opencv(path: str | os.PathLike, units_to_metres: float = 1.0) -> list[Camera]:
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"calibration file {path} does not exist")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a non-OpenCV XML surfaces as SystemError from the binding
        detail = str(exc.__cause__ or exc).strip().splitlines()[-1] if str(exc.__cause__ or exc).strip() else ""
        raise CaptureError(f"{path} is not an OpenCV FileStorage file (an <opencv_storage> XML or a %YAML:1.0 "
                           f"file){': ' + detail[:120] if detail else ''}") from None
    try:
        if not fs.isOpened():
            raise CaptureError(f"{path} is not an OpenCV FileStorage file")
        root = fs.root()
        if _first(root, _K_KEYS) is not None:  # one camera at the top level
            return [_camera_from_node(path.stem, root, str(path), units_to_metres)]
        cameras = []
        for key in root.keys():
            node = root.getNode(key)
            if node.isMap() and _first(node, _K_KEYS) is not None:
                cameras.append(_camera_from_node(key, node, f"{path}: {key}", units_to_metres))
        if not cameras:
            raise CaptureError(f"{path}: no camera with a camera_matrix found")
        return cameras
    finally:
        fs.release()


def write_opencv(path: str | os.PathLike, cameras: list[Camera]) -> None:
    """One map per camera (the layout :func:`read_opencv` reads); .yml/.yaml or .xml by extension."""
    import cv2

    path = Path(path)
    for cam in cameras:
        if not cam.name.replace("_", "").isalnum() or cam.name[0].isdigit():
            raise CaptureError(f"camera name {cam.name!r} cannot be an OpenCV FileStorage key "
                               "(letters, digits and _ only, not starting with a digit)")
    with atomic.atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        for cam in cameras:
            fs.startWriteStruct(cam.name, cv2.FileNode_MAP)
            fs.write("image_width", cam.width)
            fs.write("image_height", cam.height)
            fs.write("camera_matrix", cam.K)
            fs.write("distortion_coefficients", cam.dist.reshape(1, 5))
            fs.write("R", cam.R)
            fs.write("T", cam.t.reshape(3, 1))
            fs.endWriteStruct()
        fs.release()


QCA_UNITS = 64.0  # QTM stores intrinsics in 1/64 pixel
VIDEO_MODELS = ("none", "")  # besides models named "... Video" (Miqus Video): QTM's exports of video-only rigs


def _qca_float(node, key: str, where: str) -> float:
    value = node.get(key)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: {node.tag} needs a number in {key}, not {value!r}") from None
    if not math.isfinite(number):
        raise CaptureError(f"{where}: {node.tag} {key} is {value}")
    return number


def read_qualisys(path: str | os.PathLike, units_to_metres: float = 0.001) -> list[Camera]:
    """Cameras of a Qualisys .qca.txt calibration (positions in mm: ``units_to_metres`` 0.001 by default)."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"calibration file {path} does not exist")
    try:
        root = ET.fromstring(path.read_bytes())
    except ET.ParseError as exc:
        raise CaptureError(f"{path} is not a Qualisys calibration (.qca.txt is XML): {exc}") from None
    nodes = root.findall("cameras/camera") if root.tag == "calibration" else root.findall(".//calibration/cameras/camera")
    if not nodes:
        raise CaptureError(f"{path}: no <calibration><cameras><camera> elements: not a Qualisys .qca.txt")
    flip = np.diag([1.0, -1.0, -1.0])  # QTM camera (x right, y up, looking down -z) to OpenCV (y down, z forward)
    cameras = []
    for i, node in enumerate(nodes):
        name = (node.get("serial") or f"camera_{i + 1}").strip()
        where = f"{path}: camera {name}"
        model = (node.get("model") or "").lower()
        if node.get("active", "1") == "0" or not ("video" in model or model in VIDEO_MODELS):
            continue
        fov, intrinsic, transform = node.find("fov_video"), node.find("intrinsic"), node.find("transform")
        if fov is None or intrinsic is None or transform is None:
            raise CaptureError(f"{where}: needs fov_video, intrinsic and transform elements")
        left, top = _qca_float(fov, "left", where), _qca_float(fov, "top", where)
        width = _qca_float(fov, "right", where) - left + 1
        height = _qca_float(fov, "bottom", where) - top + 1
        f = [_qca_float(intrinsic, k, where) / QCA_UNITS for k in ("focalLengthU", "focalLengthV")]
        c = [_qca_float(intrinsic, "centerPointU", where) / QCA_UNITS - left,
             _qca_float(intrinsic, "centerPointV", where) / QCA_UNITS - top]
        dist = [_qca_float(intrinsic, k, where) / QCA_UNITS if intrinsic.get(k) is not None else 0.0
                for k in ("radialDistortion1", "radialDistortion2", "tangentalDistortion1", "tangentalDistortion2",
                          "radialDistortion3")]
        position = np.array([_qca_float(transform, k, where) for k in ("x", "y", "z")]) * units_to_metres
        M = np.array([[_qca_float(transform, f"r{a}{b}", where) for b in (1, 2, 3)] for a in (1, 2, 3)])
        if not np.allclose(M @ M.T, np.eye(3), atol=1e-4):
            raise CaptureError(f"{where}: the transform's r11..r33 are not a rotation")
        # the rows r1., r2., r3. are the camera's axes in world coordinates: world to QTM camera is M (X - C)
        R = flip @ M
        K = [[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]]
        cameras.append(_camera(name, width, height, K, dist, R, -R @ position, where))
    if not cameras:
        raise CaptureError(f"{path}: no active video camera (marker cameras have no footage to fit)")
    return cameras


def read_calibration(path: str | os.PathLike, units_to_metres: float = 1.0) -> list[Camera]:
    """Read a calibration by extension: .toml (Pose2Sim/anipose), .yml/.yaml/.xml (OpenCV), .qca.txt (Qualisys,
    millimetres: ``units_to_metres`` scales metres, so 1 keeps QTM's mm as mm * 0.001), .json (capture.json)."""
    path = Path(path)
    if path.name.lower().endswith(".qca.txt") or path.name.lower().endswith(".qca"):
        return read_qualisys(path, 0.001 * units_to_metres)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return read_toml(path, units_to_metres)
    if suffix in (".yml", ".yaml", ".xml"):
        return read_opencv(path, units_to_metres)
    if suffix == ".json":
        from .format import Capture

        return Capture.open(path.parent if path.name == "capture.json" else path).cameras
    raise CaptureError(f"{path}: unknown calibration format (use .toml, .yml, .yaml, .xml, .qca.txt or capture.json)")


def write_calibration(path: str | os.PathLike, cameras: list[Camera]) -> None:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        write_toml(path, cameras)
    elif suffix in (".yml", ".yaml", ".xml"):
        write_opencv(path, cameras)
    elif path.name == "capture.json" or suffix == ".json":
        write_capture_cameras(path, cameras)
    else:
        raise CaptureError(f"{path}: write .toml, .yml/.yaml/.xml, or an existing capture.json")


def write_capture_cameras(path: Path, cameras: list[Camera]) -> Path | None:
    """Replace the cameras of an existing capture.json (its frames, fps and players stay); the file before is
    kept beside it as capture.before-calibration-<n>.json. Returns that backup."""
    import json
    import shutil

    from .. import atomic
    from .format import Capture

    if not path.is_file():
        raise CaptureError(f"{path} does not exist: a capture.json also holds the frames, fps and players, so "
                           f"write the cameras into an existing one (or write .toml/.yml)")
    data = atomic.read_json(path, CaptureError)
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a JSON object")
    lost = [c.name for c in cameras if not (path.parent / "masks" / c.name).is_dir()]
    if lost and (path.parent / "masks").is_dir():
        raise CaptureError(f"{path}: the calibration's camera(s) {', '.join(lost)} have no masks folder in the capture "
                           f"(it has {', '.join(sorted(p.name for p in (path.parent / 'masks').iterdir()))}): "
                           f"rename them to match")
    data["cameras"] = [c.to_dict() for c in cameras]
    Capture.from_dict(path.parent, json.loads(json.dumps(data)))  # what is written must read back
    n = 1
    while (backup := path.with_name(f"capture.before-calibration-{n}.json")).exists():
        n += 1
    shutil.copy2(path, backup)
    atomic.write_json(path, data)
    return backup
