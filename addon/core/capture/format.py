"""Capture folders (``spacetime-capture/1``): read lazily, validate, write atomically.

See ``shared/spec/capture-format.md``. A 90-minute match does not fit in
memory, so nothing but ``capture.json`` is read up front: masks and footage
frames are decoded when asked for, one frame (or window) at a time.
"""
from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import atomic
from .camera import MAX_IMAGE_SIDE, Camera
from ..errors import CaptureError

# FFmpeg would print its own complaints about a damaged video on stderr, beside the one-line error we raise;
# OpenCV reads this when it first loads its FFmpeg backend, which happens after this import.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

CAPTURE_FORMAT = "spacetime-capture/1"
UNKNOWN_LABEL = 65535  # masks are returned as uint16 with "unknown foreground" normalised to this
MAX_PLAYER_ID = UNKNOWN_LABEL - 1  # player ids are the other non-zero labels of a 16-bit mask
FRAME_DIGITS = 6
# Bounds on what a capture can hold. A 90-minute match at 60 fps is 324,000 frames; a frame number of 1e9 or a
# million-pixel-wide camera is a typo or an attack, and would otherwise hang the checks or exhaust memory.
MAX_FRAMES = 2_000_000
MAX_FRAME_NUMBER = 10 ** 9
FPS_RANGE = (1.0, 1000.0)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _as_float(value) -> float | None:
    """A JSON number as a float; None for anything else, an integer too large for a float (10^400) included."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return float(value)
    except OverflowError:
        return None


def _shortened(value, limit: int = 40) -> str:
    """A JSON value for an error message, cut to its first ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def frame_name(frame: int) -> str:
    return f"{int(frame):0{FRAME_DIGITS}d}.png"


@dataclass
class Player:
    id: int
    name: str
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {**self.extra, "id": self.id, "name": self.name}


def _png_size(head: bytes) -> tuple[int, int] | None:
    """(height, width) that a PNG's header (its first 24 bytes) claims; None for data that is not a PNG."""
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return height, width


def _png_data(path: Path, expected_shape: tuple[int, int] | None, what: str) -> np.ndarray | None:
    """The bytes of an image file, or None for an empty one. A PNG whose header claims another size than
    ``expected_shape`` (or an image beyond MAX_IMAGE_SIDE) is refused before decoding: a header claiming a huge
    image would otherwise have OpenCV allocate it, or fail an assertion. ``what`` names the file in that error."""
    data = np.fromfile(str(path), dtype=np.uint8)  # also handles non-ASCII paths
    if data.size == 0:
        return None
    size = _png_size(data[:24].tobytes())
    if size is not None and (size != tuple(expected_shape or size) or max(size) > MAX_IMAGE_SIDE):
        expected = f", the camera is {expected_shape[1]}x{expected_shape[0]}" if expected_shape else \
            f", more than {MAX_IMAGE_SIDE} pixels a side"
        raise CaptureError(f"{what} {path} is {size[1]}x{size[0]}{expected}")
    return data


def _decode(data: np.ndarray, flags) -> np.ndarray | None:
    import cv2  # imported here: the rest of the core does not need OpenCV

    cv2.setLogLevel(2)  # errors only: a damaged PNG is reported once, by us, not also as an OpenCV warning
    try:
        return cv2.imdecode(data, flags)
    except cv2.error:  # a header OpenCV's decoders refuse (beyond their pixel limit): a damaged file
        return None


def _load_png(path: Path, flags, expected_shape: tuple[int, int] | None, what: str) -> np.ndarray | None:
    """The decoded image, or None for an empty or undecodable file (sizes checked as :func:`_png_data` does)."""
    data = _png_data(path, expected_shape, what)
    return None if data is None else _decode(data, flags)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    import zlib

    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)


def _grey_png_band(data: bytes) -> tuple[np.ndarray, int, tuple[int, int]] | None:
    """A greyscale PNG decoded where it is not zero: (the rows that may hold non-zero pixels, decoded (n, W) uint8
    or uint16, the first of them, the image's (height, width)); every other row is zero. None for any PNG this
    does not read exactly as OpenCV does (another colour type, interlaced, a chunk it does not know, a bad
    checksum or stream): OpenCV decodes those.

    A label mask is mostly zero. Its scanlines are inflated here (zlib), and a row whose filtered bytes are all zero
    decodes to zero unless its filter (Up, Average, Paeth) carries the row above into it: only the span from the
    first row that may not be zero to the last is decoded, by OpenCV, as a PNG of its own (the row above its first
    is zero, as above an image's first); a span whose rows are all filtered None or Sub (what OpenCV writes for a
    mask) is undone here, a running sum along each row. About half the time of decoding the whole image.
    """
    import zlib

    if len(data) < 33 or data[:8] != PNG_SIGNATURE:
        return None
    pos, idat, header = 8, [], None
    while pos + 12 <= len(data):
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + n
        if end > len(data) or zlib.crc32(data[pos + 4:end - 4]) & 0xFFFFFFFF != struct.unpack(">I", data[end - 4:end])[0]:
            return None
        body = data[pos + 8:end - 4]
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        elif kind not in (b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"):  # nothing else may change the pixels
            return None
        pos = end
    else:
        return None
    if header is None or len(header) != 13 or not idat:
        return None
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", header)
    if colour != 0 or depth not in (8, 16) or compression or filtering or interlace or not width or not height:
        return None
    stride = width * depth // 8
    size = height * (stride + 1)
    try:
        # never more than the image holds: a hostile stream inflating to gigabytes stops there (and goes to OpenCV)
        inflate = zlib.decompressobj()
        raw = inflate.decompress(b"".join(idat), size + 1)
    except zlib.error:
        return None
    if len(raw) != size:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride + 1)
    kind = rows[:, 0]
    if kind.max() > 4:
        return None
    busy = rows[:, 1:].max(axis=1) > 0
    carried = kind >= 2  # Up, Average, Paeth: a zero row takes something of the row above
    # a row may be non-zero when the last row at or before it that does not merely carry the one above has bytes
    decisive = np.where(busy | ~carried, np.arange(height), -1)
    last = np.maximum.accumulate(decisive)
    maybe = np.flatnonzero((last >= 0) & busy[np.maximum(last, 0)])
    dtype = np.uint16 if depth == 16 else np.uint8
    if len(maybe) == 0:
        return np.zeros((0, width), dtype), 0, (height, width)
    lo, hi = int(maybe[0]), int(maybe[-1]) + 1
    if kind[lo:hi].max() <= 1:  # None and Sub: each row on its own, a byte plus the byte one pixel before it
        step = depth // 8
        band = rows[lo:hi, 1:].reshape(hi - lo, width, step)
        band = np.where((kind[lo:hi] == 1)[:, None, None], np.cumsum(band, axis=1, dtype=np.uint8), band)
        band = band.reshape(hi - lo, stride)
        return (band.view(">u2").astype(np.uint16) if depth == 16 else band), lo, (height, width)
    part = PNG_SIGNATURE + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, hi - lo, depth, 0, 0, 0, 0)) \
        + _png_chunk(b"IDAT", zlib.compress(raw[lo * (stride + 1):hi * (stride + 1)], 0)) + _png_chunk(b"IEND", b"")
    band = _decode(np.frombuffer(part, np.uint8), -1)  # cv2.IMREAD_UNCHANGED
    if band is None or band.shape != (hi - lo, width) or band.dtype != dtype:
        return None
    return band, lo, (height, width)


def read_label_png(path: Path, expected_shape: tuple[int, int] | None = None, where: str = "") -> np.ndarray:
    """A label mask as uint16 with 0 background, player ids, and UNKNOWN_LABEL for unknown foreground."""
    rows, first, shape = read_label_rows(path, expected_shape, where)
    if len(rows) == shape[0]:
        return rows
    out = np.zeros(shape, np.uint16)
    out[first:first + len(rows)] = rows
    return out


def read_label_rows(path: Path, expected_shape: tuple[int, int] | None = None,
                    where: str = "") -> tuple[np.ndarray, int, tuple[int, int]]:
    """:func:`read_label_png` as (the rows (n, W) uint16 that may hold labels, the first of them, the mask's
    (height, width)): every other row is 0. A player covers a tenth of a broadcast frame's rows, so the work on
    the labels can skip the rest."""
    import cv2

    if not path.is_file():
        raise CaptureError(f"{where}{'mask ' + str(path) + ' is not a file' if path.exists() else 'missing mask ' + str(path)}")
    with open(path, "rb") as f:
        head = f.read(26)
    if head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise CaptureError(f"{where}mask {path} is not a PNG file (label masks must be lossless PNG)")
    bit_depth, colour_type = head[24], head[25]
    if bit_depth not in (8, 16):
        # OpenCV would scale a 1-, 2- or 4-bit image to 8 bits: label 1 would become 255 (unknown) or 17
        raise CaptureError(f"{where}mask {path} is a {bit_depth}-bit PNG: label masks must be 8- or 16-bit")
    if colour_type == 3:
        raise CaptureError(f"{where}mask {path} is a palette PNG: label masks must be greyscale, one label per pixel")
    data = _png_data(path, expected_shape, f"{where}mask")
    band = _grey_png_band(data.tobytes()) if data is not None and colour_type == 0 else None
    if band is not None:  # the same labels, decoded where the mask is not zero
        rows, first, shape = band
        out = rows.astype(np.uint16)
        if rows.dtype == np.uint8:
            out[rows == 255] = UNKNOWN_LABEL
        return out, first, shape
    labels = None if data is None else _decode(data, cv2.IMREAD_UNCHANGED)
    if labels is None:
        raise CaptureError(f"{where}cannot read mask {path} (a damaged PNG?)")
    if labels.ndim != 2:
        raise CaptureError(f"{where}mask {path} must be single-channel, it has {labels.shape[2]} channels")
    if labels.dtype == np.uint8:
        out = labels.astype(np.uint16)
        out[labels == 255] = UNKNOWN_LABEL
    elif labels.dtype == np.uint16:
        out = labels
    else:
        raise CaptureError(f"{where}mask {path} must be 8- or 16-bit, it is {labels.dtype}")
    return out, 0, out.shape


def encode_label_png(labels: np.ndarray) -> bytes:
    """PNG bytes of a uint16 label image: 8-bit when every id fits, else 16-bit."""
    import cv2

    labels = np.asarray(labels)
    if labels.dtype == np.uint8:
        out = labels
    else:
        known = labels[labels != UNKNOWN_LABEL]
        if known.size == 0 or int(known.max()) < 255:
            out = np.where(labels == UNKNOWN_LABEL, 255, labels).astype(np.uint8)
        else:
            out = labels.astype(np.uint16)
    ok, data = cv2.imencode(".png", out)
    if not ok:
        raise CaptureError("could not encode a mask as PNG")
    return data.tobytes()


class _VideoReader:
    """Frames of one video, decoded sequentially when possible (seeking is slow)."""

    def __init__(self, path: Path):
        import cv2

        self.path = path
        self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise CaptureError(f"cannot open footage {path}")
        self.n_frames = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._next = 0

    def read(self, index: int) -> np.ndarray | None:
        import cv2

        if index < 0:
            return None
        if index != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = self._cap.read()
        self._next = index + 1 if ok else -1
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if ok else None

    def close(self):
        self._cap.release()


class Capture:
    """A capture folder. Open with :meth:`Capture.open`; build one to write with :meth:`Capture.create`."""

    def __init__(self, root: Path, fps: float, frame_start: int, frame_end: int,
                 cameras: list[Camera], players: list[Player], extra: dict | None = None):
        self.root = Path(root)
        self.fps = float(fps)
        self.frame_start = int(frame_start)
        self.frame_end = int(frame_end)
        self.cameras = list(cameras)
        self.players = list(players)
        self.extra = dict(extra or {})
        self._videos: dict[str, _VideoReader] = {}

    # -- reading --------------------------------------------------------------- #
    @classmethod
    def open(cls, path: str | os.PathLike, check: bool = True) -> "Capture":
        """Read ``capture.json`` and check what can be checked without decoding images (``check=False``: the
        metadata only; a missing mask is then found when its frame is read, as a chunked run wants)."""
        root = Path(path)
        if not root.exists():
            raise CaptureError(f"capture folder {root} does not exist")
        if root.is_file() and root.name == "capture.json":
            root = root.parent
        meta_path = root / "capture.json"
        if not meta_path.is_file():
            raise CaptureError(f"{root} is not a capture folder: capture.json is missing")
        capture = cls.from_dict(root, atomic.read_json(meta_path, CaptureError))
        if check:
            capture.check_files()
        return capture

    @classmethod
    def from_dict(cls, root: Path, data: dict) -> "Capture":
        where = f"{Path(root) / 'capture.json'}"
        if not isinstance(data, dict):
            raise CaptureError(f"{where}: must hold a JSON object")
        fmt = data.get("format")
        if fmt != CAPTURE_FORMAT:
            raise CaptureError(f"{where}: format is {fmt!r}, this reader understands {CAPTURE_FORMAT!r}")
        for key in ("fps", "frame_start", "frame_end", "cameras"):
            if key not in data:
                raise CaptureError(f"{where}: missing {key!r}")
        fps = _as_float(data["fps"])
        if fps is None or not math.isfinite(fps) or not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
            raise CaptureError(f"{where}: fps must be a number from {FPS_RANGE[0]:g} to {FPS_RANGE[1]:g}, "
                               f"got {_shortened(data['fps'])}")
        start, end = data["frame_start"], data["frame_end"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end)):
            raise CaptureError(f"{where}: frame_start and frame_end must be integers")
        if not all(0 <= v <= MAX_FRAME_NUMBER for v in (start, end)):
            raise CaptureError(f"{where}: frame numbers must be from 0 to {MAX_FRAME_NUMBER}, got {start}..{end}")
        if end < start:
            raise CaptureError(f"{where}: the frame range {start}..{end} is empty")
        if end - start + 1 > MAX_FRAMES:
            raise CaptureError(f"{where}: {end - start + 1} frames is more than the {MAX_FRAMES} one capture can hold "
                               "(split the recording into captures)")
        if data.get("units", "meters") not in ("meters", "metres"):
            raise CaptureError(f"{where}: units must be 'meters', got {data.get('units')!r}")
        if data.get("up_axis", "Z") != "Z":
            raise CaptureError(f"{where}: up_axis must be 'Z', got {data.get('up_axis')!r}")
        cams = data["cameras"]
        if not isinstance(cams, list) or not cams:
            raise CaptureError(f"{where}: 'cameras' must be a non-empty list")
        cameras = [Camera.from_dict(c, where=f"{where}: camera {i}") for i, c in enumerate(cams)]
        names = [c.name for c in cameras]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise CaptureError(f"{where}: camera names must be unique, repeated: {', '.join(dupes)}")
        for cam in cameras:  # the players stand on the pitch, Z = 0: a camera under it cannot see them
            if cam.centre[2] <= 0:
                raise CaptureError(f"{where}: camera {cam.name!r} is at height {cam.centre[2]:.3g} m, not above the "
                                   f"pitch (Z = 0, Z up): is R transposed, or t the camera's position? "
                                   f"(t = -R @ position)")
        players = []
        if not isinstance(data.get("players", []), list):
            raise CaptureError(f"{where}: 'players' must be a list of {{\"id\": ..., \"name\": ...}} objects")
        for i, p in enumerate(data.get("players", [])):
            if not isinstance(p, dict) or not isinstance(p.get("id"), int) or isinstance(p.get("id"), bool):
                raise CaptureError(f"{where}: player {i} needs an integer 'id'")
            if not 1 <= p["id"] <= MAX_PLAYER_ID:
                raise CaptureError(f"{where}: player id {p['id']} must be between 1 and {MAX_PLAYER_ID}")
            extra = {k: v for k, v in p.items() if k not in ("id", "name")}
            players.append(Player(p["id"], str(p.get("name", f"player_{p['id']}")), extra))
        ids = [p.id for p in players]
        if len(set(ids)) != len(ids):
            raise CaptureError(f"{where}: player ids must be unique")
        known = {"format", "fps", "frame_start", "frame_end", "units", "up_axis", "cameras", "players"}
        extra = {k: v for k, v in data.items() if k not in known}
        return cls(Path(root), fps, start, end, cameras, players, extra)

    def check_files(self) -> None:
        """Every camera has a mask folder holding every frame (a listing, no decoding)."""
        for cam in self.cameras:
            folder = self.root / "masks" / cam.name
            if not folder.is_dir():
                raise CaptureError(f"camera {cam.name!r}: mask folder {folder} is missing")
            present = {int(name[:-4]) for name in os.listdir(folder)
                       if name.endswith(".png") and name[:-4].isdigit() and frame_name(int(name[:-4])) == name}
            n_missing = len(self.frames) - sum(1 for f in present if self.frame_start <= f <= self.frame_end)
            if n_missing:
                first = next(f for f in self.frames if f not in present)
                last = next(f for f in reversed(self.frames) if f not in present)
                raise CaptureError(f"camera {cam.name!r}: {n_missing} mask frame(s) missing in {folder}, "
                                   f"first {frame_name(first)}" + (f", last {frame_name(last)}" if n_missing > 1 else ""))
            video = self.root / "footage" / f"{cam.name}.mp4"
            if video.exists() and not video.is_file():
                raise CaptureError(f"camera {cam.name!r}: footage {video} is not a file")

    def validate(self, deep: bool = True, progress: Callable[[int, int], None] | None = None) -> dict[int, int]:
        """Check every mask's size and format and that every listed player appears.

        Decodes every mask (slow for long captures: the estimator checks the
        frames it reads anyway). Returns the number of camera-frames each
        player appears in.
        """
        self.check_files()
        seen = {p.id: 0 for p in self.players}
        total = len(self.frames) * len(self.cameras)
        done = 0
        for cam in self.cameras:
            for frame in self.frames:
                counts = np.bincount(self.read_mask(cam.name, frame).ravel(), minlength=UNKNOWN_LABEL + 1)
                for pid in seen:
                    seen[pid] += bool(counts[pid])
                done += 1
                if progress:
                    progress(done, total)
        for cam in self.cameras:  # footage that cannot be decoded is reported here, not halfway through a fit
            if self.footage_kind(cam.name) is not None and self.read_footage(cam.name, self.frame_start) is None \
                    and self.footage_kind(cam.name) == "video":
                raise CaptureError(f"camera {cam.name!r}: footage {self.root / 'footage' / (cam.name + '.mp4')} "
                                   f"has no decodable frame {self.frame_start}")
        absent = [pid for pid, n in seen.items() if n == 0]
        if absent:
            raise CaptureError(f"player id(s) {', '.join(map(str, absent))} never appear in any mask of {self.root}")
        return seen

    # -- accessors ------------------------------------------------------------- #
    @property
    def frames(self) -> range:
        return range(self.frame_start, self.frame_end + 1)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise CaptureError(f"capture {self.root} has no camera {name!r} (it has {', '.join(self.camera_names)})")

    def player(self, pid: int) -> Player:
        for p in self.players:
            if p.id == pid:
                return p
        raise CaptureError(f"capture {self.root} has no player {pid} (it has {', '.join(str(p.id) for p in self.players)})")

    def mask_path(self, camera: str, frame: int) -> Path:
        return self.root / "masks" / camera / frame_name(frame)

    def _check_frame(self, frame: int) -> None:
        if frame not in self.frames:
            raise CaptureError(f"frame {frame} is outside the capture's range {self.frame_start}..{self.frame_end}")

    def read_mask(self, camera: str, frame: int) -> np.ndarray:
        """The label image (H, W) uint16 of a camera and frame (unknown foreground = UNKNOWN_LABEL)."""
        self._check_frame(frame)
        cam = self.camera(camera)
        return read_label_png(self.mask_path(camera, frame), (cam.height, cam.width), where=f"camera {camera!r}: ")

    def read_mask_rows(self, camera: str, frame: int) -> tuple[np.ndarray, int]:
        """:meth:`read_mask` as (the rows that may hold labels (n, W), the first of them): the others are 0."""
        self._check_frame(frame)
        cam = self.camera(camera)
        rows, first, _shape = read_label_rows(self.mask_path(camera, frame), (cam.height, cam.width),
                                              where=f"camera {camera!r}: ")
        return rows, first

    def footage_kind(self, camera: str) -> str | None:
        """'video', 'images' or None (no colour footage for that camera)."""
        base = self.root / "footage"
        if (base / f"{camera}.mp4").is_file():
            return "video"
        if (base / camera).is_dir():
            return "images"
        return None

    def read_footage(self, camera: str, frame: int) -> np.ndarray | None:
        """The colour frame (H, W, 3) RGB uint8, or None where the camera has no footage for it."""
        self._check_frame(frame)
        kind = self.footage_kind(camera)
        if kind is None:
            return None
        cam = self.camera(camera)
        if kind == "images":
            import cv2

            path = self.root / "footage" / camera / frame_name(frame)
            if not path.is_file():
                return None
            image = _load_png(path, cv2.IMREAD_COLOR, (cam.height, cam.width), f"camera {camera!r}: footage image")
            if image is None:
                raise CaptureError(f"camera {camera!r}: cannot read footage image {path}")
            rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        else:
            reader = self._videos.get(camera)
            if reader is None:
                reader = self._videos[camera] = _VideoReader(self.root / "footage" / f"{camera}.mp4")
            path, rgb = reader.path, reader.read(frame - self.frame_start)
            if rgb is None:
                return None
        if rgb.shape[:2] != (cam.height, cam.width):  # the masks, the cameras and the crops assume the full frame
            raise CaptureError(f"camera {camera!r}: footage {path} is {rgb.shape[1]}x{rgb.shape[0]}, the camera is "
                               f"{cam.width}x{cam.height}")
        return rgb

    def close(self) -> None:
        for reader in self._videos.values():
            reader.close()
        self._videos.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- writing --------------------------------------------------------------- #
    def to_dict(self) -> dict:
        return {
            "format": CAPTURE_FORMAT,
            "fps": self.fps,
            "frame_start": self.frame_start,
            "frame_end": self.frame_end,
            "units": "meters",
            "up_axis": "Z",
            "cameras": [c.to_dict() for c in self.cameras],
            "players": [p.to_dict() for p in self.players],
            **self.extra,
        }

    @classmethod
    def create(cls, root: str | os.PathLike, fps: float, frame_start: int, frame_end: int,
               cameras: list[Camera], players: list[Player], extra: dict | None = None) -> "Capture":
        """A new capture folder with its capture.json written (validated by reading it back)."""
        root = Path(root)
        capture = cls(root, fps, frame_start, frame_end, cameras, players, extra)
        checked = cls.from_dict(root, json.loads(json.dumps(capture.to_dict())))
        (root / "masks").mkdir(parents=True, exist_ok=True)
        for cam in cameras:
            (root / "masks" / cam.name).mkdir(exist_ok=True)
        capture.write_metadata()
        return checked

    def write_metadata(self) -> None:
        atomic.write_json(self.root / "capture.json", self.to_dict())

    def write_mask(self, camera: str, frame: int, labels: np.ndarray) -> None:
        cam = self.camera(camera)
        if labels.shape != (cam.height, cam.width):
            raise CaptureError(f"camera {camera!r}: mask is {labels.shape}, the camera is {(cam.height, cam.width)}")
        atomic.write_bytes(self.mask_path(camera, frame), encode_label_png(labels))

    def write_footage_image(self, camera: str, frame: int, rgb: np.ndarray) -> None:
        import cv2

        ok, data = cv2.imencode(".png", cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR))
        if not ok:
            raise CaptureError("could not encode a footage frame")
        atomic.write_bytes(self.root / "footage" / camera / frame_name(frame), data.tobytes())


def player_silhouette(labels: np.ndarray, player_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The player's pixels and the pixels that may occlude it (every other non-zero label)."""
    mine = labels == player_id
    others = (labels != 0) & ~mine
    return mine, others
