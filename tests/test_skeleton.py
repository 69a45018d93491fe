import numpy as np
import pytest

from addon.core.skeleton import (CMU_SKELETON, FIT_JOINTS, FIT_SKELETON, FIT_TO_CMU, AnglePose, cmu_to_fit,
                                 forward_kinematics, inverse_kinematics)


def random_pose(skeleton, n, rng, scale=0.9):
    lengths = rng.uniform(0.05, 0.5, size=(n, skeleton.n_joints))
    lengths[:, 0] = 0.0
    swing = rng.normal(scale=scale, size=(n, skeleton.n_joints, 2))
    swing[:, 0] = 0.0
    return AnglePose(rng.normal(size=(n, 3)) * 10, rng.normal(size=(n, 3)), swing, lengths)


@pytest.mark.parametrize("skeleton", [FIT_SKELETON, CMU_SKELETON], ids=lambda s: s.name)
def test_positions_round_trip_through_angle_space(skeleton):
    rng = np.random.default_rng(0)
    positions = forward_kinematics(skeleton, random_pose(skeleton, 500, rng))
    angles = inverse_kinematics(skeleton, positions)
    assert np.abs(forward_kinematics(skeleton, angles) - positions).max() < 1e-6


@pytest.mark.parametrize("skeleton", [FIT_SKELETON, CMU_SKELETON], ids=lambda s: s.name)
def test_angles_round_trip_through_positions(skeleton):
    rng = np.random.default_rng(1)
    # IK output is the canonical angle-space form: FK then IK must give it back exactly.
    angles = inverse_kinematics(skeleton, forward_kinematics(skeleton, random_pose(skeleton, 500, rng)))
    again = inverse_kinematics(skeleton, forward_kinematics(skeleton, angles))
    for field in ("root_position", "root_rotation", "swing", "lengths"):
        assert np.abs(getattr(again, field) - getattr(angles, field)).max() < 1e-6, field


def test_reference_pose_has_zero_angles_and_identity_root():
    n = FIT_SKELETON.n_joints
    lengths = np.full((1, n), 0.3)
    lengths[0, 0] = 0
    pose = AnglePose(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, n, 2)), lengths)
    positions = FIT_SKELETON.forward(pose)[0]
    # Reference pose: standing, arms sideways, left on +X, facing -Y.
    assert positions[FIT_JOINTS.index("head"), 2] > positions[FIT_JOINTS.index("thorax"), 2] > 0
    assert positions[FIT_JOINTS.index("l_wrist"), 0] > 0.5 and positions[FIT_JOINTS.index("r_wrist"), 0] < -0.5
    assert positions[FIT_JOINTS.index("l_ankle"), 2] < -0.4
    back = FIT_SKELETON.inverse(positions)
    assert np.abs(back.root_rotation).max() < 1e-9 and np.abs(back.swing).max() < 1e-9


def test_zero_length_segments_pass_their_parent_frame_on():
    # The BVH conversion gives LHipJoint, LowerBack, Neck and the shoulders zero offsets.
    rng = np.random.default_rng(2)
    pose = random_pose(CMU_SKELETON, 50, rng)
    for name in ("LHipJoint", "RHipJoint", "LowerBack", "LeftFingerBase"):
        pose.lengths[:, CMU_SKELETON.index(name)] = 0.0
    positions = CMU_SKELETON.forward(pose)
    angles = CMU_SKELETON.inverse(positions)
    assert np.abs(angles.swing[:, CMU_SKELETON.index("LowerBack")]).max() == 0.0
    assert np.abs(CMU_SKELETON.forward(angles) - positions).max() < 1e-6


def test_root_rotation_follows_a_turned_body():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    positions = FIT_SKELETON.forward(random_pose(FIT_SKELETON, 1, rng))
    turn = Rotation.from_euler("z", 70, degrees=True)
    turned = turn.apply(positions[0])
    a, b = FIT_SKELETON.inverse(positions), FIT_SKELETON.inverse(turned)
    relative = Rotation.from_rotvec(b.root_rotation[0]) * Rotation.from_rotvec(a.root_rotation[0]).inv()
    assert np.degrees(relative.magnitude()) == pytest.approx(70, abs=1e-6)
    assert np.abs(a.swing - b.swing).max() < 1e-9  # the angles are relative: a turned body has the same ones


def test_mirror_maps_and_limb_swaps():
    names = FIT_SKELETON.joints
    for i, j in enumerate(FIT_SKELETON.mirror):
        if names[i].startswith("l_"):
            assert names[j] == "r_" + names[i][2:]
        elif not names[i].startswith("r_"):
            assert i == j
    assert {(names[a], names[b]) for a, b in FIT_SKELETON.arm_swap} == {("l_elbow", "r_elbow"), ("l_wrist", "r_wrist")}
    assert {(names[a], names[b]) for a, b in FIT_SKELETON.leg_swap} == {("l_knee", "r_knee"), ("l_ankle", "r_ankle")}
    cmu = CMU_SKELETON.joints
    assert cmu[CMU_SKELETON.mirror[CMU_SKELETON.index("LeftHandFinger1")]] == "RightHandFinger1"
    assert cmu[CMU_SKELETON.mirror[CMU_SKELETON.index("LThumb")]] == "RThumb"

    rng = np.random.default_rng(4)
    p = FIT_SKELETON.forward(random_pose(FIT_SKELETON, 3, rng))
    swapped = FIT_SKELETON.swap_limbs(p, legs=True)
    assert np.array_equal(swapped[:, names.index("l_knee")], p[:, names.index("r_knee")])
    assert np.array_equal(swapped[:, names.index("l_elbow")], p[:, names.index("l_elbow")])
    assert np.array_equal(FIT_SKELETON.swap_limbs(swapped, legs=True), p)


def test_mirrored_pose_is_a_pose_of_the_same_skeleton():
    rng = np.random.default_rng(5)
    p = FIT_SKELETON.forward(random_pose(FIT_SKELETON, 20, rng))
    m = FIT_SKELETON.mirror_positions(p)
    assert np.abs(FIT_SKELETON.mirror_positions(m) - p).max() < 1e-9
    # lengths exchange left for right
    assert np.allclose(FIT_SKELETON.segment_lengths(m), FIT_SKELETON.segment_lengths(p)[:, FIT_SKELETON.mirror])


def test_cmu_to_fit_mapping_follows_the_spec():
    assert FIT_TO_CMU["thorax"] == "Neck" and FIT_TO_CMU["l_shoulder"] == "LeftArm" and FIT_TO_CMU["l_ankle"] == "LeftFoot"
    positions = np.arange(31 * 3, dtype=float).reshape(31, 3)
    fit = cmu_to_fit(positions)
    assert fit.shape == (15, 3)
    assert np.array_equal(fit[FIT_JOINTS.index("head")], positions[CMU_SKELETON.index("Head")])
