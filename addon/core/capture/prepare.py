"""From footage and a calibration to a capture folder: player masks and identities (``addon.cli prepare``).

Frame numbering: frame ``i`` of every video (counting from 0) is capture frame ``frame_start + i``; the videos must
start at the same instant (cut them, or give ``frame_offsets``, when they do not). The capture spans the frames every
video has, or the first ``frame_count``.

The work is a generator (:func:`prepare_steps`) that yields its progress, so the command line prints it and a
Blender modal operator runs it a few frames per timer tick and can stop it: nothing is written into ``out`` until
the whole capture is ready in a staging folder beside it, which is then renamed, so a cancelled or failed run leaves
no half capture.
"""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .camera import Camera
from ..errors import CaptureError, SpacetimeError

MAX_FIT_PX = 16  # --fit-footage pads or crops at most this many pixels per side: more is another camera
SAMPLES = 40  # frames per camera that the background is learned from
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mts", ".mpg", ".mpeg")


@dataclass
class PrepareSettings:
    segmenter: str = "pitch"  # "pitch" or "person"
    frame_start: int = 1
    frame_count: int | None = None
    fit_footage: str | None = None  # None (sizes must match), "pad" or "crop"
    fps: float | None = None  # None: the videos' own
    copy_footage: bool = True
    frame_offsets: dict = field(default_factory=dict)  # camera -> video frames to skip at the start


class _Video:
    """One camera's footage: a video file or a folder of numbered images, read in order."""

    def __init__(self, name: str, path: Path):
        import cv2

        self.name = name
        self.path = path
        self.images: list[Path] | None = None
        if path.is_dir():
            self.images = sorted(p for p in path.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff"))
            if not self.images:
                raise CaptureError(f"camera {name!r}: {path} holds no .png or .jpg frames")
            first = cv2.imread(str(self.images[0]), cv2.IMREAD_COLOR)
            if first is None:
                raise CaptureError(f"camera {name!r}: cannot read the image {self.images[0]}")
            self.height, self.width = first.shape[:2]
            self.fps = None
            self.count = len(self.images)
            return
        if not path.is_file():
            raise CaptureError(f"camera {name!r}: the video {path} does not exist")
        cap = cv2.VideoCapture(str(path))
        ok, frame = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            cap.release()
            raise CaptureError(f"camera {name!r}: cannot read {path} as a video")
        self.height, self.width = frame.shape[:2]
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if np.isfinite(fps) and 1 <= fps <= 1000 else None
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        self.count = count if count > 0 else None  # some containers do not say: counted when read

    def frames(self, skip: int = 0) -> Iterator[np.ndarray]:
        """RGB frames from frame ``skip`` on."""
        import cv2

        if self.images is not None:
            for p in self.images[skip:]:
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if img is None:
                    raise CaptureError(f"camera {self.name!r}: cannot read the image {p}")
                if img.shape[:2] != (self.height, self.width):
                    raise CaptureError(f"camera {self.name!r}: {p.name} is {img.shape[1]}x{img.shape[0]}, the "
                                       f"first frame {self.width}x{self.height}")
                yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    return
                if index >= skip:
                    yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            cap.release()

    def counted(self) -> int:
        if self.count is None:
            self.count = sum(1 for _ in self.frames())
        return self.count


def fit_frame(frame: np.ndarray, width: int, height: int, mode: str | None) -> np.ndarray:
    """A frame brought to the camera's size: ``pad`` repeats the last rows and columns (so the grass goes on, and no
    black band looks like foreground), ``crop`` drops them. Pixel (0, 0) stays, so the calibration holds."""
    import cv2

    h, w = frame.shape[:2]
    if (w, h) == (width, height):
        return frame
    out = frame[: min(h, height), : min(w, width)]
    if mode == "pad" and (out.shape[0] < height or out.shape[1] < width):
        out = cv2.copyMakeBorder(np.ascontiguousarray(out), 0, height - out.shape[0], 0, width - out.shape[1],
                                 cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(out)


def check_footage(videos: list[_Video], cameras: dict[str, Camera], settings: PrepareSettings) -> None:
    """Sizes against the calibration, with the one-line message and the option that fixes a small difference."""
    for v in videos:
        cam = cameras[v.name]
        if (v.width, v.height) == (cam.width, cam.height):
            continue
        dw, dh = cam.width - v.width, cam.height - v.height
        small = abs(dw) <= MAX_FIT_PX and abs(dh) <= MAX_FIT_PX
        if settings.fit_footage is None:
            hint = (f": pass --fit-footage pad (or crop) to {'pad' if dw >= 0 and dh >= 0 else 'crop'} the frames to the "
                    f"calibration's size" if small else ": this footage is not from the calibrated camera (or the "
                    "calibration is for another resolution)")
            raise CaptureError(f"camera {v.name!r}: {v.path.name} is {v.width}x{v.height} but the calibration says "
                               f"{cam.width}x{cam.height}{hint}")
        if not small:
            raise CaptureError(f"camera {v.name!r}: {v.path.name} is {v.width}x{v.height} and the calibration "
                               f"{cam.width}x{cam.height}; --fit-footage fixes up to {MAX_FIT_PX} px per side, not "
                               f"{max(abs(dw), abs(dh))}")
        if settings.fit_footage == "crop" and (dw > 0 or dh > 0):
            raise CaptureError(f"camera {v.name!r}: {v.path.name} ({v.width}x{v.height}) is smaller than the "
                               f"calibration ({cam.width}x{cam.height}): use --fit-footage pad")
        if settings.fit_footage == "pad" and (dw < 0 or dh < 0):
            raise CaptureError(f"camera {v.name!r}: {v.path.name} ({v.width}x{v.height}) is larger than the "
                               f"calibration ({cam.width}x{cam.height}): use --fit-footage crop")


def open_videos(paths: dict[str, str | os.PathLike], cameras: list[Camera], settings: PrepareSettings) -> tuple[list[_Video], int, float]:
    """The videos checked against the calibration and each other: (videos, frames, fps)."""
    by_name = {c.name: c for c in cameras}
    unknown = [n for n in paths if n not in by_name]
    if unknown:
        raise CaptureError(f"--video {unknown[0]}=...: the calibration has no camera {unknown[0]!r} (it has "
                           f"{', '.join(sorted(by_name))})")
    if len(paths) < 2:
        raise CaptureError(f"give the footage of at least two cameras (--video CAMERA=PATH twice or more); got {len(paths)}")
    videos = [_Video(name, Path(p)) for name, p in paths.items()]
    check_footage(videos, by_name, settings)
    fps = settings.fps
    rates = {v.name: v.fps for v in videos if v.fps}
    if fps is None:
        if not rates:
            raise CaptureError("the footage does not say its frame rate (image folders): pass --fps")
        fps = next(iter(rates.values()))
        off = {n: r for n, r in rates.items() if abs(r - fps) > 1e-3 * fps}
        if off:
            n = next(iter(off))
            raise CaptureError(f"camera {n!r} runs at {off[n]:g} fps and camera {next(iter(rates))!r} at {fps:g}: "
                               f"convert them to one rate (or pass --fps to take them frame for frame)")
    if not (np.isfinite(fps) and 1 <= fps <= 1000):
        raise CaptureError(f"--fps must be from 1 to 1000, not {fps:g}")
    counts = {v.name: v.counted() - settings.frame_offsets.get(v.name, 0) for v in videos}
    shortest = min(counts, key=counts.get)
    longest = max(counts, key=counts.get)
    n = counts[shortest]
    if n <= 0:
        raise CaptureError(f"camera {shortest!r}: {Path(paths[shortest]).name} has no frames"
                           + (" after its offset" if settings.frame_offsets.get(shortest) else ""))
    if settings.frame_count is not None:
        if not 1 <= settings.frame_count <= n:
            raise CaptureError(f"--frames must be from 1 to {n} (the frames of the shortest footage, {shortest!r}), "
                               f"not {settings.frame_count}")
        n = settings.frame_count
    elif counts[longest] != n:
        raise CaptureError(f"camera {shortest!r} has {counts[shortest]} frames and camera {longest!r} "
                           f"{counts[longest]}: pass --frames {n} to use the first {n} of each (or cut the videos to "
                           f"one span)")
    return videos, n, float(fps)


def make_segmenter(name: str):
    """``pitch`` (grass model and static background, learned per camera) or ``person`` (MediaPipe, optional)."""
    if name == "pitch":
        return PitchSegmenter()
    if name == "person":
        from .segment_person import PersonSegmenter

        return PersonSegmenter()
    if name == "person-selfie":  # the previous person segmenter (MediaPipe's selfie model), kept to measure against
        from .segment_person import SelfieSegmenter

        return SelfieSegmenter()
    raise SpacetimeError(f"--segmenter must be pitch or person, not {name!r}")


class PitchSegmenter:
    needs_samples = True

    def learn(self, samples: np.ndarray):
        from .segment import learn_background

        return learn_background(samples)

    def foreground(self, model, frame: np.ndarray) -> np.ndarray:
        from .segment import foreground

        return foreground(model, frame)


def _sample_indices(n: int) -> set[int]:
    return set(np.linspace(0, n - 1, min(n, SAMPLES)).round().astype(int).tolist())


def prepare_steps(videos: dict[str, str | os.PathLike], cameras: list[Camera], out: str | os.PathLike,
                  settings: PrepareSettings | None = None, report: dict | None = None) -> Iterator[tuple[int, int]]:
    """Yield (done, total) while making the capture ``out``; ``report`` (a dict) receives what was found."""
    import cv2

    from ..atomic import check_output
    from .format import Capture, Player
    from .segment import detections, person_detections
    from .tracking import UNKNOWN, Tracker

    settings = settings or PrepareSettings()
    out = Path(out)
    check_output(out, "--out", folder=True)
    if out.exists() and any(out.iterdir()):
        raise SpacetimeError(f"--out {out} is not empty: prepare writes a new capture folder (choose another name, or "
                             f"remove that one)")
    segmenter = make_segmenter(settings.segmenter)
    by_name = {c.name: c for c in cameras}
    vids, n, fps = open_videos(videos, cameras, settings)
    cams = [by_name[v.name] for v in vids]
    total = n * len(vids) * (2 if getattr(segmenter, "needs_samples", False) else 1) + 2 * n + 1  # + tracking, writing, the rename
    done = 0
    yield done, total

    # pass 1: the background of each camera, from frames spread over the shot
    models = []
    for v, cam in zip(vids, cams):
        skip = settings.frame_offsets.get(v.name, 0)
        if getattr(segmenter, "needs_samples", False):
            wanted = _sample_indices(n)
            # filled frame by frame: one np.stack of 40 full frames is a single C call of seconds (its pages are
            # faulted in there), during which Ctrl-C waits
            samples = np.empty((len(wanted), cam.height, cam.width, 3), np.uint8)
            taken = 0
            for i, frame in enumerate(v.frames(skip)):
                if i >= n:
                    break
                if i in wanted:
                    samples[taken] = fit_frame(frame, cam.width, cam.height, settings.fit_footage)
                    taken += 1
                done += 1
                if i % 10 == 9:
                    yield done, total
            if taken < len(wanted):
                raise CaptureError(f"camera {v.name!r}: {v.path.name} ended after {taken} sampled frames: the "
                                   f"file is damaged or shorter than it says")
            models.append(segmenter.learn(samples))
            del samples
        else:
            models.append(segmenter.learn(None))  # the segmenter's own state for this camera
    yield done, total

    staging = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    try:
        writers = {}
        if settings.copy_footage:
            (staging / "footage").mkdir()
            for v, cam in zip(vids, cams):
                plain = (v.images is None and v.path.suffix.lower() == ".mp4" and (v.width, v.height) == (cam.width, cam.height)
                         and not settings.frame_offsets.get(v.name) and settings.frame_count in (None, v.count))
                if plain:
                    shutil.copyfile(v.path, staging / "footage" / f"{cam.name}.mp4")
                else:
                    writers[v.name] = cv2.VideoWriter(str(staging / "footage" / f"{cam.name}.mp4"),
                                                      cv2.VideoWriter_fourcc(*"mp4v"), fps, (cam.width, cam.height))
        # pass 2: foreground, detections and tracking, all cameras frame by frame
        tracker = Tracker(cams)
        fragments = []  # per frame, per camera: pieces too small to be a player, next to one
        streams = [v.frames(settings.frame_offsets.get(v.name, 0)) for v in vids]
        for f in range(n):
            per_camera, near = [], []
            for v, cam, model, stream in zip(vids, cams, models, streams):
                frame = next(stream, None)
                if frame is None:
                    raise CaptureError(f"camera {v.name!r}: {v.path.name} ended at frame {f}, before the {n} it says it has")
                frame = fit_frame(frame, cam.width, cam.height, settings.fit_footage)
                if v.name in writers:
                    writers[v.name].write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                if hasattr(segmenter, "people"):  # one mask per person: a person's pieces stay together
                    players, others = person_detections(cam, segmenter.people(model, frame))
                else:
                    players, others = detections(cam, segmenter.foreground(model, frame))
                per_camera.append(players)
                near.append([o for o in others if _next_to(o, players)])
                done += 1
            tracker.step(per_camera)
            fragments.append(near)
            done += 1
            yield done, total
        for w in writers.values():
            w.release()
        writers = {}

        ids, tracks = tracker.finish()
        if not ids:
            raise CaptureError("no player found in the footage: no moving foreground of a player's size seen by two "
                               "cameras (check the calibration against the footage, e.g. with addon.cli overlay)")
        frame_end = settings.frame_start + n - 1
        capture = Capture.create(staging, fps, settings.frame_start, frame_end, cams,
                                 [Player(i, f"player_{i}") for i in sorted(ids.values())],
                                 extra={"prepared": {"segmenter": settings.segmenter,
                                                     "videos": {v.name: str(v.path) for v in vids},
                                                     "frame_numbering": f"video frame i is capture frame {settings.frame_start} + i",
                                                     "frame_offsets": dict(settings.frame_offsets),
                                                     "fit_footage": settings.fit_footage}})
        merged = 0
        for f in range(n):
            for k, cam in enumerate(cams):
                # uint16 with the capture's unknown label: the PNG writer picks 8 bits (unknown 255) when ids fit
                labels = np.zeros((cam.height, cam.width), np.uint16)
                for d in fragments[f][k]:
                    _paint(labels, d, UNKNOWN)
                for d, label in tracker.labels_of(ids, f, k):
                    merged += label == UNKNOWN and len(d.players) > 1
                    _paint(labels, d, label, overlap=UNKNOWN)
                capture.write_mask(cam.name, settings.frame_start + f, labels)
            done += 1
            if f % 10 == 9:
                yield done, total
        if report is not None:
            report.update(players=len(ids), frames=n, fps=fps, cameras=[c.name for c in cams],
                          merged_detections=int(merged),
                          tracks={ids[t.key]: {"first_frame": settings.frame_start + t.first_frame,
                                               "frames_seen": t.seen_frames, "cameras": sorted(cams[k].name for k in t.cameras)}
                                  for t in tracks})
        Capture.open(staging)  # what was written must read back
        if out.exists():
            out.rmdir()  # checked empty above
        os.replace(staging, out)
    except BaseException:  # a failure, Ctrl-C, or a Blender operator closing the generator: no half capture
        for w in writers.values():
            w.release()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    yield total, total


def _next_to(d, players) -> bool:
    for p in players:
        x0, y0, x1, y1 = p.bbox()
        m = 0.25 * p.height
        a0, b0, a1, b1 = d.bbox()
        if a1 >= x0 - m and a0 <= x1 + m and b1 >= y0 - m and b0 <= y1 + m:
            return True
    return False


def _paint(labels: np.ndarray, d, value: int, overlap: int | None = None) -> None:
    """``d``'s pixels get ``value``; with ``overlap``, pixels another detection already gave another label get
    ``overlap`` (the masks of two people that overlap: the pixel is either's)."""
    region = labels[d.y0:d.y0 + d.height, d.x0:d.x0 + d.width]
    mask = d.mask
    clash = mask & (region != 0) & (region != value) if overlap is not None else None
    region[mask] = value
    if clash is not None:
        region[clash] = overlap


def mask_agreement(truth, prepared) -> dict:
    """IoU, player count and identity swaps of a prepared capture against one with true masks.

    Each true player is matched to the prepared id that overlaps it most over the whole capture; IoU is per
    camera-frame of the true player's pixels and its match's; an identity swap is a camera-frame where another
    prepared id overlaps the true player more. ``iou_tolerant_mean`` takes per camera-frame the best IoU against the
    truth as it is, eroded by 1 px and dilated by 1 px (true masks made by a segmenter carry such noise)."""
    true_ids = [p.id for p in truth.players]
    ours = [p.id for p in prepared.players]
    overlap = np.zeros((len(true_ids), len(ours) + 1))
    frames = list(truth.frames)
    per_frame = []
    for cam in truth.camera_names:
        for f in frames:
            t = truth.read_mask(cam, f)
            p = prepared.read_mask(cam, f)
            counts = np.zeros((len(true_ids), len(ours) + 1))
            for i, tid in enumerate(true_ids):
                mine = t == tid
                if mine.any():
                    vals = p[mine]
                    for j, oid in enumerate(ours):
                        counts[i, j] = np.count_nonzero(vals == oid)
            overlap += counts
            per_frame.append((cam, f, t, p, counts))
    match = {}
    for i, tid in enumerate(true_ids):
        j = int(np.argmax(overlap[i, :len(ours)])) if ours else -1
        match[tid] = ours[j] if j >= 0 and overlap[i, j] > 0 else None
    import cv2

    ious, tolerant, swaps = [], [], 0
    per_player = {tid: [] for tid in true_ids}
    kernel = np.ones((3, 3), np.uint8)
    iou = lambda a, b: np.count_nonzero(a & b) / max(1, np.count_nonzero(a | b))  # noqa: E731
    for cam, f, t, p, counts in per_frame:
        for i, tid in enumerate(true_ids):
            truth_px = t == tid
            if not truth_px.any():
                continue
            ours_px = p == match[tid] if match[tid] is not None else np.zeros_like(truth_px)
            ious.append(iou(truth_px, ours_px))
            per_player[tid].append(ious[-1])
            # the truth's own +-1 px noise taken out: the best of it, it eroded and it dilated by one pixel
            u8 = truth_px.view(np.uint8)
            tolerant.append(max(ious[-1], iou(cv2.erode(u8, kernel) > 0, ours_px), iou(cv2.dilate(u8, kernel) > 0, ours_px)))
            best = int(np.argmax(counts[i, :len(ours)])) if ours else -1
            if ours and counts[i, best] > 0 and ours[best] != match[tid]:
                swaps += 1
    return {"iou_mean": float(np.mean(ious)) if ious else 0.0, "iou_min": float(np.min(ious)) if ious else 0.0,
            "iou_tolerant_mean": float(np.mean(tolerant)) if tolerant else 0.0,
            # per true player: a background person one camera sees is no player (IoU 0) and weighs on the mean
            "iou_per_player": {str(k): round(float(np.mean(v)), 4) for k, v in per_player.items() if v},
            "players_true": len(true_ids), "players_found": len(ours), "swaps": swaps, "camera_frames": len(ious),
            "match": {str(k): v for k, v in match.items()}}


def prepare(videos: dict[str, str | os.PathLike], cameras: list[Camera], out: str | os.PathLike,
            settings: PrepareSettings | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Run :func:`prepare_steps` to the end; returns its report."""
    report: dict = {}
    for done, total in prepare_steps(videos, cameras, out, settings, report):
        if progress:
            progress(done, total)
    return report
