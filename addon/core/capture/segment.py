"""Player silhouettes from broadcast footage of a static camera: the ``pitch`` segmenter.

Two models, learned per camera from the footage itself:

- the *grass colour*: a Gaussian over brightness-free chromaticity (r, g) = (R, G) / (R + G + B), fitted around the
  dominant colour of the frames. Mowing stripes and shade change the brightness of grass, not its chromaticity, so
  one model covers both;
- the *static background*: per pixel, the median of sampled frames. Where a player stands on a pixel in most of the
  samples (a jump, a player who barely moves) the plain median is the player, so a pixel whose median is not grass
  but that shows grass in some samples takes the median of those grass samples instead, and a region that never
  shows grass and is no line marking is painted in from the background around it.

A pixel is foreground when it differs from the static background (hysteresis: weak differences count where they
touch strong ones, which keeps a silhouette's edge without the compression noise of the grass) and is not
grass-coloured (which drops shadows and the grass itself). Its edge is then placed where the colour is more player
than background (:func:`_matte`). Line markings, boards, scoreboards and the crowd's stands are part of the static
background, so they drop out, and a player crossing a line keeps every pixel that differs from it.

Connected pieces close to each other are grouped (a sock on a white line can split a leg), and :func:`detections`
keeps the groups whose size fits a player standing where the group touches the pitch, which the calibration gives.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera

PLAYER_HEIGHT_M = 1.8
ALPHA = 0.4  # the player share of an edge pixel's colour above which it is player
SMOOTH = 1.2  # px: the Gaussian that smooths those shares along the edge
LINE_WIDTH_PX = 5  # pitch markings up to this wide are background even where no sample shows grass


@dataclass
class GrassModel:
    mean: np.ndarray  # (2,) chromaticity (r, g)
    inv_cov: np.ndarray  # (2, 2)
    limit: float = 16.0  # squared Mahalanobis distance: 4 standard deviations

    def distance(self, rgb: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of each pixel's chromaticity from the grass colour."""
        # channel by channel: numpy's reductions over a last axis of 3 are several times slower
        r, g, b = (rgb[..., i].astype(np.float32) for i in range(3))
        total = r + g + b + np.float32(1.0)
        d0 = r / total - np.float32(self.mean[0])
        d1 = g / total - np.float32(self.mean[1])
        a, ab, c = (np.float32(v) for v in (self.inv_cov[0, 0], self.inv_cov[0, 1], self.inv_cov[1, 1]))
        return a * d0 * d0 + 2 * ab * d0 * d1 + c * d1 * d1

    def is_grass(self, rgb: np.ndarray) -> np.ndarray:
        # very dark pixels have no reliable chromaticity (black boots, shadowed shorts): never grass
        bright = np.maximum(np.maximum(rgb[..., 0], rgb[..., 1]), rgb[..., 2]) > 24
        return (self.distance(rgb) < self.limit) & bright


def fit_grass(samples: np.ndarray) -> GrassModel:
    """The grass colour of RGB frames (..., 3): the dominant chromaticity, refined on the pixels near it."""
    from ..errors import CaptureError

    pixels = samples.reshape(-1, 3)
    if len(pixels) > 400_000:  # the model has 5 numbers: a regular subsample is plenty
        pixels = pixels[:: len(pixels) // 400_000]
    x = pixels.astype(np.float64)
    total = x.sum(axis=1) + 1.0
    chroma = np.stack([x[:, 0] / total, x[:, 1] / total], axis=1)
    bright = pixels.max(axis=1) > 24
    chroma = chroma[bright]
    if len(chroma) < 100:
        raise CaptureError("the footage is black: no grass colour to learn")
    # start from the mode of a coarse histogram (robust to a crowd or boards filling part of the frame)
    hist, ex, ey = np.histogram2d(chroma[:, 0], chroma[:, 1], bins=64, range=[[0, 1], [0, 1]])
    i, j = np.unravel_index(np.argmax(hist), hist.shape)
    mean = np.array([(ex[i] + ex[i + 1]) / 2, (ey[j] + ey[j + 1]) / 2])
    cov = np.diag([0.01 ** 2, 0.01 ** 2])
    for _ in range(6):
        d = chroma - mean
        inv = np.linalg.inv(cov)
        near = np.einsum("ni,ij,nj->n", d, inv, d) < 9.0
        if near.sum() < 50:
            break
        mean = chroma[near].mean(axis=0)
        cov = np.cov(chroma[near].T) + np.eye(2) * 1e-6
    share = float(near.mean())
    if share < 0.2:
        raise CaptureError(f"the footage has no dominant grass colour (the most common colour covers {100 * share:.0f} % "
                           f"of the frame): use --segmenter person for footage without a pitch")
    # the refinement's 3-sigma core underestimates the spread of the whole grass distribution
    return GrassModel(mean, np.linalg.inv(cov * 1.5))


def is_white(rgb: np.ndarray) -> np.ndarray:
    """Bright and unsaturated: line markings."""
    x = rgb.astype(np.int16)
    return (x.min(axis=-1) > 110) & (x.max(axis=-1) - x.min(axis=-1) < 70)


@dataclass
class Background:
    """The static background of one camera and what its pixels are."""
    image: np.ndarray  # (H, W, 3) uint8
    grass: GrassModel
    filled: np.ndarray  # (H, W) bool: no sample showed the background here; it was painted in from around
    low: int = 12  # weak / strong colour differences (0-255, largest channel) of the hysteresis
    high: int = 30


def learn_background(samples: np.ndarray, grass: GrassModel | None = None) -> Background:
    """The background from RGB samples (S, H, W, 3) uint8 of one static camera, spread over the shot."""
    grass = grass or fit_grass(samples[:: max(1, len(samples) // 5), ::4, ::4])  # a small copy: 5 numbers to fit
    n = len(samples)
    # by bands of rows: a whole-frame partition of 40 frames is one C call of about a second, during which Ctrl-C
    # waits; bands let it through at once (and need less memory)
    median = np.empty(samples.shape[1:], samples.dtype)
    for top in range(0, samples.shape[1], 64):
        band = samples[:, top:top + 64]
        median[top:top + 64] = np.partition(band, n // 2, axis=0)[n // 2]
    suspicious = ~grass.is_grass(median)
    ys, xs = np.nonzero(suspicious)
    image = median.copy()
    filled = np.zeros(suspicious.shape, bool)
    if len(ys):
        values = samples[:, ys, xs]  # (S, P, 3)
        grassy = grass.is_grass(values)  # (S, P)
        count = grassy.sum(axis=0)
        seen = count >= max(2, n // 5)  # a few grass samples may be mixed edge pixels: measured best at 1 in 5
        if seen.any():
            v = values[:, seen].astype(np.float32)
            v[~grassy[:, seen]] = np.nan
            image[ys[seen], xs[seen]] = np.rint(np.nanmedian(v, axis=0)).astype(np.uint8)
        # Never grass in any sample: a line marking, a board, the stands, or a player who stays on the pixel
        # (a jump on the spot). Markings are white, and the edges of lines (white blurred into green) are thin;
        # what is neither had its background hidden in every sample, and is painted in from around it (which
        # continues the grass and the lines it crosses; measured on the development set against taking the grass
        # model alone there: IoU 0.793 -> 0.819 on the jump, 0.837 -> 0.854 on a walk).
        import cv2

        white = is_white(median[ys, xs])
        static = np.zeros(suspicious.shape, np.uint8)
        static[ys[~seen & ~white], xs[~seen & ~white]] = 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (LINE_WIDTH_PX + 2, LINE_WIDTH_PX + 2))
        hidden = cv2.morphologyEx(static, cv2.MORPH_OPEN, kernel)
        if hidden.any():
            hidden = cv2.dilate(hidden, np.ones((5, 5), np.uint8))
            image = cv2.inpaint(image, hidden, 5, cv2.INPAINT_TELEA)
            filled = hidden.astype(bool)
    return Background(image, grass, filled)


def foreground(background: Background, frame: np.ndarray) -> np.ndarray:
    """Boolean (H, W) foreground of one RGB frame."""
    import cv2

    b0, b1, b2 = cv2.split(cv2.absdiff(frame, background.image))
    diff = cv2.max(cv2.max(b0, b1), b2)  # the largest channel (numpy's max over the last axis is 10x slower)
    weak = diff > background.low
    # grass-coloured differences are shade and compression on the grass, not players
    candidates = np.flatnonzero(weak)
    if len(candidates):
        flat = frame.reshape(-1, 3)
        weak.reshape(-1)[candidates[background.grass.is_grass(flat[candidates])]] = False
    n, labels, stats, _ = cv2.connectedComponentsWithStats(weak.view(np.uint8), connectivity=8)
    out = np.zeros_like(weak)
    if n <= 1:
        return out
    strong = np.zeros(n, bool)
    strong[np.unique(labels[weak & (diff > background.high)])] = True
    strong[0] = False
    for k in np.flatnonzero(strong):
        x, y, w, h, _area = stats[k]
        x0, y0 = max(x - 4, 0), max(y - 4, 0)
        x1, y1 = min(x + w + 4, weak.shape[1]), min(y + h + 4, weak.shape[0])
        region = labels[y0:y1, x0:x1] == k
        out[y0:y1, x0:x1] |= _matte(frame[y0:y1, x0:x1], background.image[y0:y1, x0:x1], region,
                                    diff[y0:y1, x0:x1] > background.high)
    return out


def _matte(frame: np.ndarray, background: np.ndarray, region: np.ndarray, strong: np.ndarray) -> np.ndarray:
    """The pixels of ``region`` that are more player than background.

    Compression and the camera's blur mix the colours along a silhouette's edge, so a threshold on the colour
    difference makes players a pixel too fat (or too thin). Each pixel is instead placed on the line from its
    background colour to the colour of the solid player pixels around it (the strong pixels one pixel inside the
    edge, averaged over 7 x 7). That fraction, smoothed over about a pixel (compression makes single edge pixels
    flicker; the silhouette's true edge is smooth), decides: more than ALPHA is player. Measured on the development
    set against no smoothing: IoU 0.846 -> 0.862 (0.819 -> 0.840 on the jump, 0.809 -> 0.837 on the run).
    """
    import cv2

    inner = cv2.erode(strong.view(np.uint8), np.ones((3, 3), np.uint8)).astype(np.float32)
    count = cv2.boxFilter(inner, -1, (7, 7), normalize=False)
    player = cv2.boxFilter(frame.astype(np.float32) * inner[..., None], -1, (7, 7), normalize=False)
    player /= np.maximum(count, 1e-6)[..., None]
    bg = background.astype(np.float32)
    towards = player - bg
    alpha = ((frame.astype(np.float32) - bg) * towards).sum(axis=2) / np.maximum((towards * towards).sum(axis=2), 1.0)
    # no solid player pixel nearby (thin parts: fingers, a far player's arm): the hysteresis decides
    soft = np.where(count > 0, np.clip(alpha, 0.0, 1.0), 1.0) * region
    if SMOOTH > 0:
        soft = cv2.GaussianBlur(soft.astype(np.float32), (0, 0), SMOOTH)
    return region & (soft > ALPHA)


class Detection:
    """One group of foreground pixels in one camera and frame. The pixels are kept bit-packed (a shot's
    detections stay in memory until the tracker has numbered the players)."""

    def __init__(self, x0: int, y0: int, mask: np.ndarray, centroid: np.ndarray, foot: np.ndarray,
                 expected_height: float, touches_border: bool = False):
        self.x0, self.y0 = int(x0), int(y0)
        self.height, self.width = mask.shape
        self._bits = np.packbits(mask, axis=None)
        self.area = int(np.count_nonzero(mask))
        self.centroid = centroid  # (2,) pixels
        self.foot = foot  # (2,) pixels: the middle of the group's lowest pixels
        self.expected_height = expected_height  # px of a standing player with the feet at ``foot`` (0: off the pitch)
        self.touches_border = touches_border
        self.players: list = []  # track keys this detection belongs to (filled by the tracker)
        # one person's own mask (a segmenter that tells people apart): never two players merged into one blob,
        # so a track with no detection of its own is hidden or missed here, not inside this one
        self.one_person = False

    @property
    def mask(self) -> np.ndarray:
        """Bool crop of the group, its top-left at (x0, y0)."""
        return np.unpackbits(self._bits, count=self.height * self.width).reshape(self.height, self.width).astype(bool)

    def bbox(self) -> tuple[int, int, int, int]:
        return self.x0, self.y0, self.x0 + self.width - 1, self.y0 + self.height - 1


def point_at_height(camera: Camera, uv: np.ndarray, height: float) -> np.ndarray | None:
    """Where the ray through a pixel meets the horizontal plane Z = ``height`` (None if it never does ahead)."""
    origin, direction = camera.rays(np.asarray(uv, dtype=np.float64)[None])
    d = direction[0]
    if abs(d[2]) < 1e-6:
        return None
    s = (height - origin[2]) / d[2]
    return origin + s * d if s > 0 else None


def ground_point(camera: Camera, uv: np.ndarray) -> np.ndarray | None:
    """Where the ray through a pixel meets the pitch plane Z = 0 (None above the horizon)."""
    return point_at_height(camera, uv, 0.0)


def expected_height(camera: Camera, ground: np.ndarray | None) -> float:
    """Image height in px of a standing player with the feet at ``ground`` (0 when not in front of the camera)."""
    if ground is None:
        return 0.0
    uv, z = camera.project_with_depth(np.array([ground, ground + [0.0, 0.0, PLAYER_HEIGHT_M]]))
    if (z <= 0).any():
        return 0.0
    return float(np.linalg.norm(uv[1] - uv[0]))


def detections(camera: Camera, fg: np.ndarray, min_size: float = 0.3, max_size: float = 1.7) -> tuple[list[Detection], list[Detection]]:
    """Player-sized groups of foreground pixels, and the rest (too small, too large or off the pitch).

    Pieces within a few pixels of each other form one group. A group is a player (or players merged) when its
    height is from ``min_size`` to ``max_size`` times that of a player standing where its lowest pixels touch the
    pitch; a group cut by the frame border only needs to be no taller than that.
    """
    import cv2

    h, w = fg.shape
    grouped = cv2.dilate(fg.view(np.uint8), np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grouped, connectivity=8)
    players, others = [], []
    for k in range(1, n):
        x, y, bw, bh, _area = stats[k]
        crop = (labels[y:y + bh, x:x + bw] == k) & fg[y:y + bh, x:x + bw]
        _add(camera, crop, x, y, (h, w), min_size, max_size, players, others)
    return players, others


def person_detections(camera: Camera, people: list[np.ndarray], min_size: float = 0.3,
                      max_size: float = 1.7) -> tuple[list[Detection], list[Detection]]:
    """One detection per person's mask (a segmenter that tells people apart): every piece of a person is that
    person's, however far apart (an arm cut off by the other arm's shadow), and two people stay two even where their
    silhouettes touch. The size test is :func:`detections`'s."""
    players, others = [], []
    for mask in people:
        if mask.any():
            _add(camera, mask, 0, 0, mask.shape, min_size, max_size, players, others)
    for d in players + others:
        d.one_person = True
    return players, others


def _add(camera, crop, x, y, shape, min_size, max_size, players, others) -> None:
    h, w = shape
    if not crop.any():
        return
    rows = np.flatnonzero(crop.any(axis=1))
    cols = np.flatnonzero(crop.any(axis=0))
    crop = crop[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    x0, y0 = x + cols[0], y + rows[0]
    ys, xs = np.nonzero(crop)
    bottom = ys >= ys.max() - max(1, crop.shape[0] // 20)
    foot = np.array([x0 + xs[bottom].mean(), y0 + ys.max() + 0.5])
    centroid = np.array([x0 + xs.mean(), y0 + ys.mean()])
    border = x0 == 0 or y0 == 0 or x0 + crop.shape[1] >= w or y0 + crop.shape[0] >= h
    e = expected_height(camera, ground_point(camera, foot))
    det = Detection(int(x0), int(y0), crop, centroid, foot, e, border)
    tall = crop.shape[0]
    fits = e > 0 and tall <= max_size * e and crop.shape[1] <= 4.0 * e and (border or tall >= min_size * e) \
        and len(ys) >= 0.01 * e * e
    (players if fits else others).append(det)
