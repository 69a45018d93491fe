"""The ``person`` segmenter: for footage without a pitch (a lab, a gym, a street), where no grass model applies.

Each person's silhouette comes from MediaPipe Pose's segmentation (BlazePose, ``model_complexity=1``): a person
detector finds the body, the landmark model looks at that body's region of the frame at full resolution and returns
its landmarks and a mask of that body alone. Furniture, boxes, mats, shadows and a skeleton model are no body, so
they are never in it (MediaPipe's selfie model, which sees the whole frame at 256x144, picked up a box and floor mats
on the real lab recording; see README "From footage to a capture" for the comparison).

BlazePose follows one person per instance, so per camera:

- one instance in video mode follows the most prominent person over the shot on the whole frame (its landmarks give
  the next frame's region, which holds the person even where the detector alone would miss a body cut by the frame
  border);
- every ``SEARCH_EVERY`` frames, the frame with the people already found painted out is searched again (a
  still-image instance) for one more person, up to ``MAX_PEOPLE``; a person found so is followed in the frames
  between searches on a crop around where it was, with the others painted out.

The models ship inside the ``mediapipe`` wheel (releases up to 0.10.14 carry ``mediapipe.solutions`` with
``pose_landmark_full.tflite`` and ``pose_detection.tflite``; later ones dropped them), so nothing is downloaded at run
time. It is an optional extra (``make person-segmenter``): the add-on works without it, and asking for it without it
installed says how to get it. For small broadcast players use the ``pitch`` segmenter.
"""
from __future__ import annotations

import numpy as np

from ..errors import SpacetimeError

INSTALL_HINT = ("the person segmenter needs MediaPipe 0.10.14 with its bundled pose models: `make person-segmenter` "
                "(or `.venv/bin/pip install --no-deps mediapipe==0.10.14 absl-py attrs flatbuffers 'protobuf>=4.25.3,<5'`; "
                "or use --segmenter pitch for broadcast football)")
THRESHOLD = 0.5  # the mask's probability above which a pixel is the person
MAX_PEOPLE = 4  # people per camera and frame
SEARCH_EVERY = 5  # frames between searches for more people (a search costs a detector pass per person found)
MIN_HEIGHT_SHARE = 0.08  # a person's mask shorter than this share of the frame's height is too small to segment well
CORE = (11, 12, 23, 24)  # BlazePose's shoulders and hips: a body is there when the model sees them


def load_mediapipe(solution: str = "pose"):
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's and TensorFlow Lite's start-up chatter on stderr
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import warnings

    # protobuf 4's deprecation notice, raised by MediaPipe's own code at every first frame
    warnings.filterwarnings("ignore", message="SymbolDatabase.GetPrototype", category=UserWarning)
    try:
        import mediapipe as mp  # noqa: F401
    except ImportError:
        raise SpacetimeError(INSTALL_HINT) from None
    solutions = getattr(mp, "solutions", None)
    if solutions is None or not hasattr(solutions, solution):
        raise SpacetimeError(f"mediapipe {getattr(mp, '__version__', '?')} has no bundled {solution} model; "
                             + INSTALL_HINT)
    return getattr(solutions, solution)


def _muted(make):
    import sys

    from ..quiet import fd_muted

    with fd_muted(sys.stderr):  # absl and TensorFlow Lite announce themselves from C++ at the first frame
        return make()


class _Camera:
    """One camera's BlazePose instances and the people found in its previous frame."""

    def __init__(self, pose_module):
        self.module = pose_module
        self.main = None  # video mode, whole frame
        self.still = None  # still-image mode: searches and crops
        self.others: list[tuple[int, int, int, int]] = []  # boxes (x0, y0, x1, y1) of the people after the first
        self.frame = 0

    def _instance(self, video: bool):
        return _muted(lambda: self.module.Pose(static_image_mode=not video, model_complexity=1,
                                               enable_segmentation=True, smooth_segmentation=video,
                                               min_detection_confidence=0.5, min_tracking_confidence=0.5))

    def run(self, image: np.ndarray, video: bool) -> np.ndarray | None:
        if video and self.main is None:
            self.main = self._instance(True)
        if not video and self.still is None:
            self.still = self._instance(False)
        instance = self.main if video else self.still
        image = np.ascontiguousarray(image)
        if getattr(instance, "_warm", False):
            result = instance.process(image)
        else:  # TensorFlow Lite's delegates report from their threads at the first frame
            result = _muted(lambda: instance.process(image))
            instance._warm = True
        if result.pose_landmarks is None or result.segmentation_mask is None:
            return None
        seen = [result.pose_landmarks.landmark[i].visibility for i in CORE]
        if max(seen) < 0.5:  # not a body: the model's guess at one
            return None
        mask = np.asarray(result.segmentation_mask) > THRESHOLD
        return mask if mask.any() else None


def _box(mask: np.ndarray, grow: float = 0.0) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    my, mx = grow * (rows[-1] - rows[0] + 1), grow * (cols[-1] - cols[0] + 1)
    return (int(max(0, cols[0] - mx)), int(max(0, rows[0] - my)), int(min(w, cols[-1] + 1 + mx)),
            int(min(h, rows[-1] + 1 + my)))


def _painted_out(frame: np.ndarray, people: list[np.ndarray]) -> np.ndarray:
    """The frame with the people found painted a flat grey (dilated: their edges would look like a body's)."""
    import cv2

    covered = np.zeros(frame.shape[:2], np.uint8)
    for m in people:
        covered |= m.view(np.uint8)
    grow = max(3, int(0.02 * frame.shape[0]))
    covered = cv2.dilate(covered, np.ones((grow, grow), np.uint8)) > 0
    out = frame.copy()
    out[covered] = 127
    return out


class PersonSegmenter:
    """Per camera (``learn`` gives each its state), the union of the silhouettes of the people BlazePose finds."""

    needs_samples = False

    def __init__(self):
        self._module = load_mediapipe("pose")

    def learn(self, samples):  # nothing to learn from the footage: a camera's model is its BlazePose instances
        return _Camera(self._module)

    def people(self, model: _Camera, frame: np.ndarray) -> list[np.ndarray]:
        """Boolean (H, W) masks, one per person found in this frame."""
        h = frame.shape[0]
        found = []
        first = model.run(frame, video=True)
        if first is not None:
            found.append(first)
        # the people after the first: where they were, on a crop, each with the others painted out
        boxes = []
        for x0, y0, x1, y1 in model.others:
            mask = self._on_crop(model, frame, found, (x0, y0, x1, y1))
            if mask is not None and not _overlaps(mask, found):
                found.append(mask)
                boxes.append(_box(mask, 0.25))
        if model.frame % SEARCH_EVERY == 0:
            while len(found) < MAX_PEOPLE:
                mask = model.run(_painted_out(frame, found) if found else frame, video=False)
                if mask is None or _overlaps(mask, found):
                    break
                found.append(mask)
                if len(found) > 1:
                    boxes.append(_box(mask, 0.25))
        model.others = boxes[: MAX_PEOPLE - 1]
        model.frame += 1
        return [m for m in found if _tall_enough(m, h)]

    def _on_crop(self, model, frame, found, box):
        x0, y0, x1, y1 = box
        image = _painted_out(frame, found) if found else frame
        mask = model.run(image[y0:y1, x0:x1], video=False)
        if mask is None:
            return None
        full = np.zeros(frame.shape[:2], bool)
        full[y0:y1, x0:x1] = mask
        return full

    def foreground(self, model: _Camera, frame: np.ndarray) -> np.ndarray:
        out = np.zeros(frame.shape[:2], bool)
        for m in self.people(model, frame):
            out |= m
        return out


def _overlaps(mask: np.ndarray, found: list[np.ndarray]) -> bool:
    """A second look at a person already found (the painted-out edge, or the same body again)."""
    area = np.count_nonzero(mask)
    return any(np.count_nonzero(mask & m) > 0.3 * min(area, np.count_nonzero(m)) for m in found)


def _tall_enough(mask: np.ndarray, frame_height: int) -> bool:
    rows = np.flatnonzero(mask.any(axis=1))
    return len(rows) > 0 and rows[-1] - rows[0] + 1 >= MIN_HEIGHT_SHARE * frame_height


class SelfieSegmenter:
    """MediaPipe's selfie segmentation on the whole frame (at 256x144): the previous person segmenter, kept to
    measure against (``make_segmenter("person-selfie")``)."""

    needs_samples = False

    def __init__(self, threshold: float = 0.5):
        self._module = load_mediapipe("selfie_segmentation")
        self.threshold = threshold

    def learn(self, samples):
        return {}

    def foreground(self, model: dict, frame: np.ndarray) -> np.ndarray:
        if "model" not in model:
            model["model"] = _muted(lambda: self._module.SelfieSegmentation(model_selection=1))
        mask = getattr(model["model"].process(np.ascontiguousarray(frame)), "segmentation_mask", None)
        if mask is None:
            return np.zeros(frame.shape[:2], bool)
        return np.asarray(mask) > self.threshold
