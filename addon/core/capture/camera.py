"""OpenCV pinhole cameras, as the capture format defines them.

A world point X maps to camera coordinates ``R @ X + t`` (x right, y down, z
forward), then to pixels through the distortion ``(k1, k2, p1, p2, k3)`` and
``K``. Pixel (0, 0) is the centre of the top-left pixel.

Also the exact conversion to and from a Blender camera's parameters (focal
length, sensor, lens shift, resolution, pixel aspect, world matrix), kept here
free of ``bpy`` so that it is testable and reusable; the Blender layer only
copies these numbers onto a camera object.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CaptureError

OPENCV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0])  # Blender cameras look down -Z with +Y up
# What a real camera can have. Values beyond these are typos (millimetres as metres), unit mix-ups or attacks, and
# would overflow the projection instead of failing with a message.
MAX_IMAGE_SIDE = 32768  # pixels
FOCAL_RANGE_PX = (1.0, 1e6)
MAX_CAMERA_DISTANCE_M = 10_000.0  # from the world origin: a stadium fits in a few hundred metres
MAX_DISTORTION = 1e3
# What a lens and a sensor give, beyond the overflow guards above: a 2x anamorphic squeeze is the widest pixel
# aspect in use (fy = 1 px is a typo); sensor pixels are not sheared (a skew of 0.1 fx shears them by 6 degrees);
# 1 degree is a 2,000 mm lens on a 35 mm sensor, where a player filling a 1080-px-high frame is 200 m away, and a
# pinhole (non-fisheye) lens model stops well short of 180 degrees.
MAX_PIXEL_ASPECT = 3.0
MAX_SKEW = 0.1
FIELD_OF_VIEW_DEG = (1.0, 170.0)
# A lens the polynomial model describes shows the image's corner within a factor of 2 of where a pinhole would
# (even a fisheye's 130-degree view is within 0.5); beyond that the coefficients are in the wrong units or order.
MAX_DISTORTION_RATIO = 2.0
_LENS_GRID = 17  # pixels per image side where the lens is checked to be invertible


@dataclass
class Camera:
    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.dist = np.concatenate([dist, np.zeros(5 - len(dist))]) if len(dist) < 5 else dist
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.width = int(self.width)
        self.height = int(self.height)

    # -- conversions --------------------------------------------------------- #
    @classmethod
    def from_dict(cls, data: dict, where: str = "camera") -> "Camera":
        """A camera from its capture.json entry, validated (raises CaptureError)."""
        if not isinstance(data, dict):
            raise CaptureError(f"{where}: a camera must be an object, got {type(data).__name__}")
        missing = [k for k in ("name", "width", "height", "K", "R", "t") if k not in data]
        if missing:
            raise CaptureError(f"{where}: missing {', '.join(missing)}")
        name = data["name"]
        if not isinstance(name, str) or not name or any(c in name for c in "/\\") or name in (".", ".."):
            raise CaptureError(f"{where}: camera name {name!r} is not a usable folder name")
        where = f"camera {name!r}"
        for key in ("K", "R", "t", "dist"):
            if key in data and not _all_numbers(data[key]):
                raise CaptureError(f"{where}: {key} must hold numbers (not strings, null or true/false)")
        try:
            K = np.asarray(data["K"], dtype=np.float64)
            R = np.asarray(data["R"], dtype=np.float64)
            t = np.asarray(data["t"], dtype=np.float64)
            dist = np.asarray(data.get("dist", [0.0] * 5), dtype=np.float64).ravel()
            width, height = data["width"], data["height"]
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: an integer too large for a float
            raise CaptureError(f"{where}: K, R, t and dist must be numbers ({exc})") from None
        if not (isinstance(width, int) and isinstance(height, int)) or isinstance(width, bool) or isinstance(height, bool) \
                or not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
            raise CaptureError(f"{where}: width and height must be whole pixels from 1 to {MAX_IMAGE_SIDE}, "
                               f"got {width!r} x {height!r}")
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise CaptureError(f"{where}: K and R must be 3x3 and t must have 3 numbers "
                               f"(got K {K.shape}, R {R.shape}, t {t.shape})")
        if dist.size not in (4, 5, 8):
            raise CaptureError(f"{where}: dist must be (k1, k2, p1, p2[, k3]), got {dist.size} numbers")
        if dist.size == 8 and np.any(dist[5:]):
            raise CaptureError(f"{where}: the rational distortion model (k4..k6) is not supported")
        if not np.all(np.isfinite(K)) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)) or not np.all(np.isfinite(dist)):
            raise CaptureError(f"{where}: K, R, t and dist must be finite")
        check_rotation(R, where)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[1:, 0]) or K[2, 1] != 0 or K[2, 2] != 1:
            raise CaptureError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with positive focal lengths")
        lo, hi = FOCAL_RANGE_PX
        if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi) or abs(K[0, 1]) > hi \
                or not (-width <= K[0, 2] <= 2 * width and -height <= K[1, 2] <= 2 * height):
            raise CaptureError(f"{where}: K is not a camera's: focal lengths must be {lo:g} to {hi:g} px and the "
                               f"principal point near the {width}x{height} image (got fx {K[0, 0]:g}, fy {K[1, 1]:g}, "
                               f"cx {K[0, 2]:g}, cy {K[1, 2]:g})")
        if np.abs(dist).max(initial=0.0) > MAX_DISTORTION:
            raise CaptureError(f"{where}: distortion coefficients beyond +-{MAX_DISTORTION:g} are not a lens's: {dist.tolist()}")
        aspect = K[0, 0] / K[1, 1]
        if not 1.0 / MAX_PIXEL_ASPECT <= aspect <= MAX_PIXEL_ASPECT:
            raise CaptureError(f"{where}: K is not a camera's: fx / fy = {aspect:.3g} (fx {K[0, 0]:g}, fy {K[1, 1]:g}), "
                               f"pixels are at most {MAX_PIXEL_ASPECT:g} times wider than high or high than wide")
        if abs(K[0, 1]) > MAX_SKEW * K[0, 0]:
            raise CaptureError(f"{where}: K is not a camera's: the skew K[0][1] = {K[0, 1]:g} is more than "
                               f"{MAX_SKEW:g} fx ({K[0, 0]:g}): sensor pixels are not sheared (skew is 0 or nearly)")
        camera = cls(name, width, height, K, dist[:5], R, t)
        camera.check_lens(where)
        fov = camera.field_of_view_deg()
        lo, hi = FIELD_OF_VIEW_DEG
        if not lo <= max(fov) <= hi:
            raise CaptureError(f"{where}: the image spans {fov[0]:.3g} x {fov[1]:.3g} degrees (fx {K[0, 0]:g}, fy "
                               f"{K[1, 1]:g} px for {width}x{height}): lenses give {lo:g} to {hi:g} degrees; "
                               f"are K and width/height in the same pixels?")
        distance = float(np.linalg.norm(R.T @ t))
        if distance > MAX_CAMERA_DISTANCE_M:
            raise CaptureError(f"{where}: the camera is {distance:.3g} m from the world origin (more than "
                               f"{MAX_CAMERA_DISTANCE_M:g} m): is t in millimetres? t must be in metres")
        return camera

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist))

    # -- projection ----------------------------------------------------------- #
    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) in camera coordinates."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def project(self, points: np.ndarray, shift: np.ndarray | None = None) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3), plus an optional 2D camera shift."""
        uv, _ = self.project_with_depth(points)
        if shift is not None:
            uv = uv + np.asarray(shift, dtype=np.float64)
        return uv

    def project_with_depth(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) and depths (...) along the optical axis."""
        cam = self.to_camera(points)
        z = cam[..., 2]
        safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
        xy = cam[..., :2] / safe[..., None]
        return self.normalised_to_pixels(self.distort(xy)), z

    def normalised_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        K = self.K
        u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
        v = K[1, 1] * xy[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def pixels_to_normalised(self, uv: np.ndarray) -> np.ndarray:
        K = self.K
        uv = np.asarray(uv, dtype=np.float64)
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=-1)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply (k1, k2, p1, p2, k3) to normalised coordinates (OpenCV's model)."""
        if not self.has_distortion:
            return xy
        k1, k2, p1, p2, k3 = self.dist[:5]
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_distorted: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Invert :meth:`distort` by Newton's method (vectorised)."""
        if not self.has_distortion:
            return xy_distorted
        target = np.asarray(xy_distorted, dtype=np.float64)
        xy = target.copy()
        for _ in range(iterations):
            residual = self.distort(xy) - target
            if np.max(np.abs(residual), initial=0.0) < 1e-14:
                break
            dx, dy, det = self._distortion_jacobian(xy)
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            step_x = (dy[..., 1] * residual[..., 0] - dy[..., 0] * residual[..., 1]) / det
            step_y = (-dx[..., 1] * residual[..., 0] + dx[..., 0] * residual[..., 1]) / det
            xy = xy - np.stack([step_x, step_y], axis=-1)
        return xy

    def _distortion_jacobian(self, xy: np.ndarray, h: float = 1e-7):
        """The columns d distort / dx and d distort / dy (..., 2) at normalised points xy (..., 2), and their
        determinant (...): by finite differences, cheap and exact enough for a smooth polynomial."""
        dx = (self.distort(xy + [h, 0.0]) - self.distort(xy)) / h
        dy = (self.distort(xy + [0.0, h]) - self.distort(xy)) / h
        return dx, dy, dx[..., 0] * dy[..., 1] - dy[..., 0] * dx[..., 1]

    def without_distortion(self) -> "Camera":
        """The same camera with a pinhole lens: it sees at :meth:`undistorted_pixels` what this one shows."""
        if not self.has_distortion:
            return self
        return Camera(self.name, self.width, self.height, self.K, np.zeros(5), self.R, self.t)

    def undistorted_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) where :meth:`without_distortion` sees what this camera shows at ``uv``."""
        if not self.has_distortion:
            return np.asarray(uv, dtype=np.float64)
        return self.normalised_to_pixels(self.undistort(self.pixels_to_normalised(uv)))

    def rays(self, uv: np.ndarray, shift: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World rays (origin (3,), unit directions (..., 3)) through pixels (..., 2).

        ``shift`` is the 2D camera shift that :meth:`project` adds, so that
        ``rays(project(X, s), s)`` passes through X.
        """
        uv = np.asarray(uv, dtype=np.float64)
        if shift is not None:
            uv = uv - np.asarray(shift, dtype=np.float64)
        xy = self.undistort(self.pixels_to_normalised(uv))
        cam_dirs = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        world = cam_dirs @ self.R  # R^T @ d for each row
        world /= np.linalg.norm(world, axis=-1, keepdims=True)
        return self.centre, world

    def field_of_view_deg(self) -> tuple[float, float]:
        """The angles (degrees) between the rays through the left and right, and the top and bottom image edges,
        lens distortion included."""
        cx, cy = self.K[0, 2], self.K[1, 2]
        edges = np.array([[-0.5, cy], [self.width - 0.5, cy], [cx, -0.5], [cx, self.height - 0.5]])
        xy = self.undistort(self.pixels_to_normalised(edges))
        rays = np.concatenate([xy, np.ones((4, 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return tuple(float(np.degrees(np.arccos(np.clip(rays[a] @ rays[b], -1.0, 1.0)))) for a, b in ((0, 1), (2, 3)))

    def check_lens(self, where: str) -> None:
        """The lens distortion must map the scene onto the image one to one, as a lens does: a fold (a radius
        where the distortion turns back, or a point where the map's Jacobian changes sign) would show one scene
        point at two pixels, and :meth:`rays` could not undo it."""
        if not self.has_distortion:
            return
        k1, k2, _p1, _p2, k3 = self.dist[:5]
        corners = np.array([[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5],
                            [self.width - 0.5, self.height - 0.5]])
        reach = float(np.linalg.norm(self.pixels_to_normalised(corners), axis=1).max())
        # the radial part, r (1 + k1 r^2 + k2 r^4 + k3 r^6), must grow from the centre out to the farthest corner;
        # it may reach it no farther out than the widest field of view allows
        r = np.linspace(0.0, np.tan(np.radians(FIELD_OF_VIEW_DEG[1] / 2.0)), 20001)
        r2 = r * r
        radius = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        slope = 1 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * 7 * k3))
        inside = np.flatnonzero(radius >= reach)
        end = inside[0] if len(inside) else len(r)
        if end == len(r) or np.any(slope[:end + 1] <= 0):
            raise CaptureError(f"{where}: the lens distortion {np.round(self.dist, 6).tolist()} folds the "
                               f"{self.width}x{self.height} image (it turns back before the image's corners): "
                               f"not a lens's; are the coefficients in OpenCV's order (k1, k2, p1, p2, k3)?")
        ratio = reach / max(r[end], 1e-12)
        if not 1.0 / MAX_DISTORTION_RATIO <= ratio <= MAX_DISTORTION_RATIO:
            raise CaptureError(f"{where}: the lens distortion {np.round(self.dist, 6).tolist()} shows the image's "
                               f"corner at {ratio:.3g} times the radius a pinhole would: lenses stay within "
                               f"{1.0 / MAX_DISTORTION_RATIO:g} to {MAX_DISTORTION_RATIO:g}")
        u, v = np.meshgrid(np.linspace(-0.5, self.width - 0.5, _LENS_GRID), np.linspace(-0.5, self.height - 0.5, _LENS_GRID))
        target = self.pixels_to_normalised(np.stack([u.ravel(), v.ravel()], axis=-1))
        with np.errstate(all="ignore"):  # a Newton that runs away is what this looks for
            xy = self.undistort(target, iterations=50)
            _dx, _dy, det = self._distortion_jacobian(xy)
            miss = np.abs(self.normalised_to_pixels(self.distort(xy)) - self.normalised_to_pixels(target)).max()
        if not (np.all(np.isfinite(xy)) and miss < 1e-3 and np.all(det > 0)):  # NaN fails each comparison
            raise CaptureError(f"{where}: the lens distortion {np.round(self.dist, 6).tolist()} folds the "
                               f"{self.width}x{self.height} image (no pixel-to-ray map undoes it): not a lens's; "
                               f"the tangential coefficients p1, p2 of real lenses are a few thousandths")

    def looks_at(self, points: np.ndarray) -> np.ndarray:
        """Boolean (...) of points in front of the camera and inside the image."""
        uv, z = self.project_with_depth(points)
        return (z > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= self.width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= self.height - 0.5)


def _all_numbers(value, depth: int = 0) -> bool:
    """Nested lists of ints and floats only: numpy would otherwise read "3.5" or true as a number."""
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    return isinstance(value, list) and depth < 3 and all(_all_numbers(v, depth + 1) for v in value)


def check_rotation(R: np.ndarray, where: str, tolerance: float = 1e-4) -> None:
    R = np.asarray(R, dtype=np.float64)
    error = np.abs(R @ R.T - np.eye(3)).max()
    if error > tolerance or abs(np.linalg.det(R) - 1.0) > tolerance:
        raise CaptureError(f"{where}: R is not a rotation matrix (|R R^T - I| = {error:.2e}, det = {np.linalg.det(R):.4f})")


def look_at(name: str, centre, target, width: int, height: int, focal_px: float, up=(0.0, 0.0, 1.0)) -> Camera:
    """A level camera at ``centre`` looking at ``target`` (principal point at the image centre)."""
    centre = np.asarray(centre, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    K = np.array([[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name, width, height, K, np.zeros(5), R, -R @ centre)


# --------------------------------------------------------------------------- #
# Blender camera parameters (no bpy here)
# --------------------------------------------------------------------------- #
@dataclass
class BlenderCameraParams:
    """What a Blender camera needs to reproduce an OpenCV camera exactly.

    Blender's pixel grid puts pixel edges at integers (NDC -1 is the left edge
    of pixel 0), the capture format puts pixel centres there: the principal
    point moves by half a pixel. Lens shift is in units of the sensor-fitted
    image side; non-square pixels use the pixel aspect.
    """

    lens: float
    sensor_width: float
    sensor_height: float
    sensor_fit: str
    shift_x: float
    shift_y: float
    resolution_x: int
    resolution_y: int
    pixel_aspect_x: float
    pixel_aspect_y: float
    matrix_world: np.ndarray  # 4x4


SENSOR_WIDTH_MM = 36.0


def blender_params(camera: Camera) -> BlenderCameraParams:
    """Blender camera settings that reproduce ``camera`` (skew and distortion cannot be)."""
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    W, H = camera.width, camera.height
    # Pixel aspect: Blender draws a pixel pixel_aspect_x wide and _y high; fy = fx * ax / ay.
    if fy >= fx:
        aspect_x, aspect_y = 1.0, fx / fy
    else:
        aspect_x, aspect_y = fy / fx, 1.0
    # With sensor_fit HORIZONTAL the sensor width spans the image width.
    lens = fx * SENSOR_WIDTH_MM / W
    # Blender measures lens shift in the fitted sensor side (the width here),
    # in x-pixel units; a y pixel is ycor = aspect_y / aspect_x of those units.
    ycor = aspect_y / aspect_x
    shift_x = ((W - 1) / 2.0 - cx) / W
    shift_y = (cy - (H - 1) / 2.0) * ycor / W
    world = np.eye(4)
    world[:3, :3] = camera.R.T @ OPENCV_TO_BLENDER_CAMERA
    world[:3, 3] = camera.centre
    return BlenderCameraParams(
        lens=float(lens), sensor_width=SENSOR_WIDTH_MM, sensor_height=SENSOR_WIDTH_MM * H / W,
        sensor_fit="HORIZONTAL", shift_x=float(shift_x), shift_y=float(shift_y),
        resolution_x=W, resolution_y=H, pixel_aspect_x=float(aspect_x), pixel_aspect_y=float(aspect_y),
        matrix_world=world,
    )


def camera_from_blender_params(name: str, params: BlenderCameraParams, dist=None) -> Camera:
    """The OpenCV camera a Blender camera shows (inverse of :func:`blender_params`).

    Handles every sensor fit, so that cameras an artist set up by hand convert too.
    """
    W, H = int(params.resolution_x), int(params.resolution_y)
    ax, ay = float(params.pixel_aspect_x), float(params.pixel_aspect_y)
    ycor = ay / ax
    fit = params.sensor_fit
    if fit == "AUTO":  # Blender: the larger displayed side, with the sensor width
        fit = "HORIZONTAL" if ax * W >= ay * H else "VERTICAL"
        sensor = params.sensor_width
    else:
        sensor = params.sensor_width if fit == "HORIZONTAL" else params.sensor_height
    view_size = W if fit == "HORIZONTAL" else ycor * H  # the fitted side, in x-pixel units
    fx = params.lens / sensor * view_size
    fy = fx / ycor
    cx = (W - 1) / 2.0 - params.shift_x * view_size
    cy = (H - 1) / 2.0 + params.shift_y * view_size / ycor
    world = np.asarray(params.matrix_world, dtype=np.float64)
    rotation = world[:3, :3]
    scale = np.linalg.norm(rotation, axis=0)
    rotation = rotation / scale  # a scaled camera object still looks the same way
    R = (rotation @ OPENCV_TO_BLENDER_CAMERA).T
    t = -R @ world[:3, 3]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(name, W, H, K, np.zeros(5) if dist is None else dist, R, t)
