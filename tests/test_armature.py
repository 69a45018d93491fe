"""Keyframed armatures from a result, reruns that keep the old action, and BVH / FBX / glTF exports re-imported."""
import numpy as np
import pytest

from addon.core.results.joints import read_joints
from addon.core.skeleton import FIT_JOINTS

EXPORTS = ["bvh", "fbx", "glb"]


@pytest.fixture
def keyed(blender, sample_path):
    from addon.blender import armature

    gt = read_joints(sample_path / "gt.json")
    (obj,) = armature.players_from_result(blender.context.scene, gt)
    return blender, obj, gt.players["1"]


def test_armature_keys_reproduce_the_result(keyed):
    from addon.blender import armature

    bpy, obj, track = keyed
    joints = armature.armature_joints(obj, track.frames)
    assert np.abs(joints - track.positions).max() < 2e-3  # the truth's own bone lengths vary by < 1 mm
    action = obj.animation_data.action
    assert action.name == "Player 1 v1"
    assert (bpy.context.scene.frame_start, bpy.context.scene.frame_end) == (1, 60)


def test_a_rerun_keeps_the_previous_action(keyed, sample_path):
    from addon.blender import armature

    bpy, obj, _track = keyed
    result = read_joints(sample_path.parent / "reference_results" / "s02_walk_3cam.naive.json")
    (again,) = armature.players_from_result(bpy.context.scene, result)
    assert again == obj  # the same armature: the user's object is not replaced
    actions = {a.name: a for a in bpy.data.actions}
    assert set(actions) == {"Player 1 v1", "Player 1 v2"} and actions["Player 1 v1"].use_fake_user
    assert obj.animation_data.action.name == "Player 1 v2"


@pytest.mark.parametrize("fmt", EXPORTS)
def test_exports_reimport_with_the_same_joints(keyed, tmp_path, fmt):
    from addon.blender import armature

    bpy, obj, track = keyed
    path = tmp_path / f"player.{fmt}"
    armature.export_armature(obj, path, fmt)
    assert path.is_file() and not list(tmp_path.glob(".*"))  # written atomically
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if fmt == "bvh":
        bpy.ops.import_anim.bvh(filepath=str(path), frame_start=1, use_fps_scale=False)
    elif fmt == "fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    imported = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    frames = track.frames[::7]
    offset = 1 - int(track.frames[0]) if fmt == "glb" else 0  # glTF keeps times, not frame numbers: frame 1 = t 0
    joints = armature.armature_joints(imported, frames + offset)
    assert np.abs(joints - track.positions[::7]).max() < 5e-3, fmt


def test_core_bvh_reads_back_with_the_core_reader(tmp_path, sample_path):
    from addon.core.database.bvh import parse_bvh
    from addon.core.results.bvh_export import write_bvh
    from addon.core.skeleton import BVH_TO_WORLD

    track = read_joints(sample_path / "gt.json").players["1"]
    keep = np.r_[0:20, 25:60]  # a gap: the unfitted frames hold the nearest pose
    write_bvh(tmp_path / "p.bvh", track.frames[keep], track.positions[keep], 25.0, naming="mixamo")
    bvh = parse_bvh(tmp_path / "p.bvh")
    assert bvh.n_frames == 60 and "mixamorig:LeftForeArm" in bvh.joints and abs(bvh.fps - 25.0) < 1e-3
    world = bvh.global_positions() @ BVH_TO_WORLD.T
    names = {"pelvis": "Hips", "l_elbow": "LeftForeArm", "r_knee": "RightLeg", "head": "Head", "l_ankle": "LeftFoot"}
    from addon.core.skeleton import FIT_JOINTS

    for joint, node in names.items():
        got = world[:, bvh.index(f"mixamorig:{node}")]
        assert np.abs(got[:20] - track.positions[:20, FIT_JOINTS.index(joint)]).max() < 2e-3, joint


def test_run_all_stages_in_blender_then_save_reopen_and_export(blender, walks_db, tmp_path):
    """The panel's path: import a capture, run every stage, key armatures, save and reopen, export."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    capture = generate_capture(CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh")], n_frames=10, n_cameras=2,
                                           seed=4, footage=None), tmp_path / "cap")
    bpy = blender
    assert bpy.ops.spacetime.import_capture(directory=str(capture)) == {"FINISHED"}
    scene = bpy.context.scene
    scene.spacetime.database_path = str(walks_db.path)
    scene.spacetime.result_path = str(tmp_path / "result.json")
    assert bpy.ops.spacetime.estimate() == {"FINISHED"}
    result = read_joints(tmp_path / "result.json")
    (obj,) = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    from addon.blender import armature

    track = result.players["1"]
    assert np.abs(armature.armature_joints(obj, track.frames) - track.positions).max() < 2e-3
    # the one-click fix re-keys the armature (a new action; the old one is kept)
    assert bpy.ops.spacetime.flip_limbs(filepath=str(tmp_path / "result.json"), player="1", frame=5, limbs="LEGS") == {"FINISHED"}
    from addon.core.skeleton import FIT_SKELETON

    fixed = read_joints(tmp_path / "result.json").players["1"]
    assert np.allclose(fixed.positions[4:], FIT_SKELETON.swap_limbs(track.positions[4:], legs=True), atol=1e-5)
    keyed_now = armature.armature_joints(obj, fixed.frames)
    # knees and ankles follow the fix (within the armature's fixed bone lengths: a swapped thigh crosses the pelvis)
    legs = [FIT_JOINTS.index(j) for j in ("l_knee", "l_ankle", "r_knee", "r_ankle")]
    to_fixed = np.linalg.norm(keyed_now[4:, legs] - fixed.positions[4:, legs], axis=-1).mean()
    to_old = np.linalg.norm(keyed_now[4:, legs] - track.positions[4:, legs], axis=-1).mean()
    assert to_fixed < 0.05 and to_fixed < 0.25 * to_old
    assert obj.animation_data.action.name == "Player 1 v2"
    # then re-optimise the segment after the fix: a new final stage and a new action
    bpy.context.scene.frame_set(6)
    assert bpy.ops.spacetime.reoptimise_segment(player="1") == {"FINISHED"}
    assert obj.animation_data.action.name == "Player 1 v3"
    assert (tmp_path / "result.before-reoptimise-1.json").is_file()
    track = read_joints(tmp_path / "result.json").players["1"]
    # a segment's rerun keeps per-frame arrays of the whole track (the frames not rerun keep their old values)
    final = track.extra["final"]
    assert len(final["E_s"]) == len(track.frames) and np.shape(final["shifts"])[0] == len(track.frames)
    keyed_now = armature.armature_joints(obj, track.frames)
    assert np.abs(keyed_now - track.positions).max() < 2e-3  # the optimised lengths are shared: the armature fits
    # the per-frame error curves are keyed on the armature
    paths = {fc.data_path for fc in _fcurves(obj.animation_data)}
    assert {'["spacetime_E_t"]', '["spacetime_E_s"]'} <= paths
    blend = tmp_path / "fit.blend"
    assert bpy.ops.spacetime.overlays() == {"CANCELLED"}  # this capture has no footage: said, not failed silently
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    reopened = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert bpy.context.scene.spacetime.result_path == str(tmp_path / "result.json")
    assert np.abs(armature.armature_joints(reopened, track.frames) - keyed_now).max() < 1e-4
    assert bpy.ops.spacetime.export_players(directory=str(tmp_path / "out"), file_format="fbx") == {"FINISHED"}
    assert (tmp_path / "out" / "player_1.fbx").is_file() and (tmp_path / "out" / "result.json").is_file()


def _fcurves(anim):
    action = anim.action
    if hasattr(action, "layers") and len(action.layers):  # slotted actions (4.4+)
        from bpy_extras import anim_utils

        return anim_utils.action_get_channelbag_for_slot(action, anim.action_slot).fcurves
    return action.fcurves
