"""The one table of body parts: which bone of the template's CMU skeleton belongs to which part, and its label.

Two stages label pixels with it. The consistency stage (:mod:`.consistency`) renders the coarse parts (the ten
limb segments, torso and head) and lets optical flow vote on left against right. Articulated billboards
(:mod:`.billboards`) cut the footage into the detailed parts (hands and feet separate, so that a quad per part
can follow the bone it belongs to). A detailed part folds into the coarse part that carries it.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .skeleton import CMU_SKELETON


class Part(NamedTuple):
    label: int  # pixel value in the detailed part images (0: not the player)
    start: str  # the capture-format joints of the bone the part hangs on
    end: str
    extension: float  # metres the part reaches beyond the bone's end (the head above the neck, a hand, a foot)
    coarse: str  # the part of the consistency stage's label images that holds it


PARTS = {
    "torso": Part(1, "pelvis", "thorax", 0.0, "torso"),
    "head": Part(2, "thorax", "head", 0.18, "head"),
    "l_upper_arm": Part(3, "l_shoulder", "l_elbow", 0.0, "l_upper_arm"),
    "l_lower_arm": Part(4, "l_elbow", "l_wrist", 0.0, "l_lower_arm"),
    "r_upper_arm": Part(5, "r_shoulder", "r_elbow", 0.0, "r_upper_arm"),
    "r_lower_arm": Part(6, "r_elbow", "r_wrist", 0.0, "r_lower_arm"),
    "l_upper_leg": Part(7, "l_hip", "l_knee", 0.0, "l_upper_leg"),
    "l_lower_leg": Part(8, "l_knee", "l_ankle", 0.0, "l_lower_leg"),
    "r_upper_leg": Part(9, "r_hip", "r_knee", 0.0, "r_upper_leg"),
    "r_lower_leg": Part(10, "r_knee", "r_ankle", 0.0, "r_lower_leg"),
    "l_hand": Part(11, "l_elbow", "l_wrist", 0.12, "l_lower_arm"),
    "r_hand": Part(12, "r_elbow", "r_wrist", 0.12, "r_lower_arm"),
    "l_foot": Part(13, "l_knee", "l_ankle", 0.12, "l_lower_leg"),
    "r_foot": Part(14, "r_knee", "r_ankle", 0.12, "r_lower_leg"),
}
# CMU bone -> detailed part (every other bone: the torso)
BONE_PART = {
    "Head": "head", "Neck": "head", "Neck1": "head",
    "LeftArm": "l_upper_arm", "LeftForeArm": "l_lower_arm", "RightArm": "r_upper_arm", "RightForeArm": "r_lower_arm",
    "LeftHand": "l_hand", "LeftFingerBase": "l_hand", "LeftHandFinger1": "l_hand", "LThumb": "l_hand",
    "RightHand": "r_hand", "RightFingerBase": "r_hand", "RightHandFinger1": "r_hand", "RThumb": "r_hand",
    "LeftUpLeg": "l_upper_leg", "LeftLeg": "l_lower_leg", "LeftFoot": "l_foot", "LeftToeBase": "l_foot",
    "RightUpLeg": "r_upper_leg", "RightLeg": "r_lower_leg", "RightFoot": "r_foot", "RightToeBase": "r_foot",
}
# The coarse label images: index = label.
COARSE_PARTS = ("background", "torso", "head", "l_upper_arm", "l_lower_arm", "r_upper_arm", "r_lower_arm",
                "l_upper_leg", "l_lower_leg", "r_upper_leg", "r_lower_leg")


def _mirror_labels(kind: str) -> dict[int, int]:
    """Coarse label -> the label of the same part on the other side, for the arms or the legs."""
    names = [n for n in COARSE_PARTS if n.endswith(kind)]
    return {COARSE_PARTS.index(n): COARSE_PARTS.index(("r_" if n[0] == "l" else "l_") + n[2:]) for n in names}


ARM_MIRROR = _mirror_labels("_arm")
LEG_MIRROR = _mirror_labels("_leg")


def vertex_parts(weights: np.ndarray, detailed: bool = False) -> np.ndarray:
    """(V,) part label of each template vertex by its dominant bone: coarse labels (:data:`COARSE_PARTS`), or the
    detailed ones (:data:`PARTS`) with ``detailed``."""
    def label(bone: str) -> int:
        part = BONE_PART.get(bone, "torso")
        return PARTS[part].label if detailed else COARSE_PARTS.index(PARTS[part].coarse)

    table = np.array([label(name) for name in CMU_SKELETON.joints], dtype=np.uint8)
    return table[np.argmax(weights, axis=1)]
