"""The ``person`` segmenter: for footage without a pitch (a lab, a street), where no grass model applies.

It runs MediaPipe's selfie-segmentation model on the CPU. The model ships inside the ``mediapipe`` wheel (releases
up to 0.10.14 carry ``mediapipe.solutions.selfie_segmentation``; later ones dropped the bundled model), so nothing is
downloaded at run time. It is an optional extra: the add-on works without it, and asking for it without it installed
says how to get it. Frames are segmented whole, so it suits players that fill a good part of the frame; for small
broadcast players use the ``pitch`` segmenter.
"""
from __future__ import annotations

import numpy as np

from .errors import SpacetimeError

INSTALL_HINT = ("the person segmenter needs MediaPipe with its bundled selfie-segmentation model: "
                "`.venv/bin/pip install mediapipe==0.10.14` (or use --segmenter pitch for broadcast football)")


def load_mediapipe():
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's and TensorFlow Lite's start-up chatter on stderr
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    try:
        import mediapipe as mp  # noqa: F401
    except ImportError:
        raise SpacetimeError(INSTALL_HINT) from None
    solutions = getattr(mp, "solutions", None)
    if solutions is None or not hasattr(solutions, "selfie_segmentation"):
        raise SpacetimeError(f"mediapipe {getattr(mp, '__version__', '?')} has no bundled selfie-segmentation model; "
                             + INSTALL_HINT)
    return solutions.selfie_segmentation


class PersonSegmenter:
    needs_samples = False

    def __init__(self, threshold: float = 0.5):
        self._module = load_mediapipe()
        self.threshold = threshold
        self._model = None

    def learn(self, samples):  # nothing to learn from the footage
        return None

    def foreground(self, model, frame: np.ndarray) -> np.ndarray:
        if self._model is None:
            import sys

            from ..blender_env import fd_muted

            with fd_muted(sys.stderr):  # absl and TensorFlow Lite announce themselves from C++ at the first frame
                self._model = self._module.SelfieSegmentation(model_selection=1)  # the landscape model: whole bodies
                result = self._model.process(np.ascontiguousarray(frame))
        else:
            result = self._model.process(np.ascontiguousarray(frame))
        mask = getattr(result, "segmentation_mask", None)
        if mask is None:
            return np.zeros(frame.shape[:2], bool)
        return np.asarray(mask) > self.threshold
