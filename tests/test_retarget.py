"""Retargeting fitted motion onto Rigify, Mixamo-named and A-pose rigs in real bpy, headless and from the operator.

The fitted motion is a CMU walk's 15 joints (the retargeter reads only joint positions per frame); the checks are
per bone against the fitted segments' directions, per planted frame against the held foot position and the floor,
and per bone between Blender and a re-import of the exported FBX.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.results import retarget as rt
from addon.core.database.bvh import load_clip
from addon.core.results.joints import JointsFile, PlayerTrack, write_joints
from addon.core.skeleton import FIT_JOINTS, cmu_to_fit

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "data" / "mocap" / "cmu_mb" / "07_01.bvh"  # a walk: planted feet every step
J = {n: i for i, n in enumerate(FIT_JOINTS)}


@pytest.fixture(scope="module")
def walk():
    positions = cmu_to_fit(load_clip(WALK, 25.0).positions)[:60]
    frames = np.arange(1, len(positions) + 1)
    return frames, positions


@pytest.fixture
def result_file(tmp_path, walk):
    frames, positions = walk
    path = tmp_path / "result.json"
    write_joints(path, JointsFile({"3": PlayerTrack(frames, positions)}, {"fps": 25.0}))
    return path


def _build(bpy, name, bones, matrix_world=None):
    """An armature from world-space (head, tail, parent, roll) per bone."""
    from mathutils import Matrix

    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    if matrix_world is not None:
        obj.matrix_world = Matrix(matrix_world)
    inv = np.linalg.inv(np.array(obj.matrix_world))
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    made = {}
    for bone, (head, tail, parent, roll) in bones.items():
        b = data.edit_bones.new(bone)
        b.head = (inv @ np.r_[head, 1.0])[:3]
        b.tail = (inv @ np.r_[tail, 1.0])[:3]
        b.roll = roll
        if parent:
            b.parent = made[parent]
            b.use_connect = np.allclose(made[parent].tail, b.head, atol=1e-6)
        made[bone] = b
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def _humanoid(names, arm_drop_deg, prefix=""):
    """World-space bones of a 1.6 m humanoid facing -Y with arms ``arm_drop_deg`` below horizontal."""
    a = np.radians(arm_drop_deg)
    out = {}

    def add(role, head, tail, parent, roll=0.0):
        out[prefix + names[role]] = (np.array(head, float), np.array(tail, float),
                                     prefix + names[parent] if parent else None, roll)

    add("hips", (0, 0, 0.92), (0, 0, 1.02), None)
    add("spine", (0, 0, 1.02), (0, 0, 1.15), "hips")
    add("spine1", (0, 0, 1.15), (0, 0, 1.28), "spine")
    add("neck", (0, 0, 1.42), (0, 0, 1.52), "spine1")
    add("head", (0, 0, 1.52), (0, 0, 1.70), "neck")
    for s, x in (("l", 1.0), ("r", -1.0)):
        sh = np.array([0.17 * x, 0, 1.40])
        el = sh + 0.27 * np.array([x * np.cos(a), 0, -np.sin(a)])
        wr = el + 0.25 * np.array([x * np.cos(a), 0, -np.sin(a)])
        add(f"{s}_clavicle", (0.03 * x, 0, 1.38), sh, "spine1", 0.3 * x)
        add(f"{s}_upper_arm", sh, el, f"{s}_clavicle", 0.5 * x)
        add(f"{s}_forearm", el, wr, f"{s}_upper_arm", -0.4 * x)
        add(f"{s}_hand", wr, wr + 0.08 * (wr - el) / np.linalg.norm(wr - el), f"{s}_forearm")
        add(f"{s}_thigh", (0.09 * x, 0, 0.90), (0.09 * x, 0.01, 0.50), "hips", 0.2 * x)
        add(f"{s}_shin", (0.09 * x, 0.01, 0.50), (0.09 * x, 0.03, 0.08), f"{s}_thigh")
        add(f"{s}_foot", (0.09 * x, 0.03, 0.08), (0.09 * x, -0.12, 0.0), f"{s}_shin")
    return out


MIXAMO = {"hips": "Hips", "spine": "Spine", "spine1": "Spine1", "neck": "Neck", "head": "Head",
          **{f"{s}_{k}": f"{side}{v}" for s, side in (("l", "Left"), ("r", "Right"))
             for k, v in (("clavicle", "Shoulder"), ("upper_arm", "Arm"), ("forearm", "ForeArm"), ("hand", "Hand"),
                          ("thigh", "UpLeg"), ("shin", "Leg"), ("foot", "Foot"))}}
COMMON = {"hips": "Pelvis", "spine": "Spine", "spine1": "Chest", "neck": "Neck", "head": "Head",
          **{f"{s}_{k}": f"{side}_{v}" for s, side in (("l", "L"), ("r", "R"))
             for k, v in (("clavicle", "Clavicle"), ("upper_arm", "UpperArm"), ("forearm", "Forearm"),
                          ("hand", "Hand"), ("thigh", "Thigh"), ("shin", "Calf"), ("foot", "Foot"))}}
# a Mixamo FBX comes in at 1/100 scale, turned a quarter about X (bones in centimetres, Y up)
MIXAMO_WORLD = [[0.01, 0, 0, 0], [0, 0, -0.01, 0], [0, 0.01, 0, 0], [0, 0, 0, 1]]


def _rigify(bpy):
    import addon_utils

    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    assert bpy.ops.pose.rigify_generate() == {"FINISHED"}
    rig = bpy.data.objects["rig"]
    bpy.ops.object.mode_set(mode="OBJECT")
    return rig


@pytest.fixture
def rigify_off():
    yield
    import addon_utils

    addon_utils.disable("rigify", default_set=True)  # a process exiting with Rigify's classes registered hangs


def _make_rig(bpy, kind):
    if kind == "rigify":
        return _rigify(bpy)
    if kind == "mixamo":
        return _build(bpy, "Mixamo", _humanoid(MIXAMO, 0.0, "mixamorig:"), MIXAMO_WORLD)
    return _build(bpy, "APose", _humanoid(COMMON, 45.0))


def _world_bones(bpy, obj, names, frame):
    bpy.context.scene.frame_set(int(frame))
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph)
    mw = np.array(ev.matrix_world)
    out = {}
    for n in names:
        pb = ev.pose.bones[n]
        out[n] = ((mw @ np.r_[np.array(pb.head), 1.0])[:3], (mw @ np.r_[np.array(pb.tail), 1.0])[:3])
    return out


def _angle(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


def _direction_errors(bpy, obj, bone_map, frames, positions, rigify):
    errs = {}
    checked = {r: b for r, b in bone_map.items() if r != "hips" and not (rigify and r == "spine")}
    if rigify:  # the deforming chain follows the FK controls
        checked.update({"l_upper_arm_org": "ORG-upper_arm.L", "r_forearm_org": "ORG-forearm.R",
                        "l_thigh_org": "ORG-thigh.L", "r_shin_org": "ORG-shin.R", "l_forearm_def": "DEF-forearm.L",
                        "r_upper_arm_def": "DEF-upper_arm.R"})
    for k in range(0, len(frames), 6):
        world = _world_bones(bpy, obj, set(checked.values()) | {bone_map["l_thigh"], bone_map["r_thigh"],
                                                                bone_map["neck"]}, frames[k])
        P = positions[k]
        # the whole torso: from between the thighs to the neck's base, along the fitted pelvis to thorax
        pelvis = 0.5 * (world[bone_map["l_thigh"]][0] + world[bone_map["r_thigh"]][0])
        errs.setdefault("torso (pelvis to neck)", []).append(
            _angle(world[bone_map["neck"]][0] - pelvis, P[J["thorax"]] - P[J["pelvis"]]))
        for role, bone in checked.items():
            _p, a, b = rt.ROLES[role.replace("_org", "").replace("_def", "")]
            head, tail = world[bone]
            errs.setdefault(role, []).append(_angle(tail - head, P[J[b]] - P[J[a]]))
        lateral = world[bone_map["l_thigh"]][0] - world[bone_map["r_thigh"]][0]
        errs.setdefault("hips (lateral)", []).append(_angle(lateral, P[J["l_hip"]] - P[J["r_hip"]]))
    return {r: max(v) for r, v in errs.items()}


@pytest.mark.parametrize("kind", ["rigify", "mixamo", "apose"])
def test_retarget_follows_the_fit_keeps_feet_planted_and_exports(blender, walk, tmp_path, kind, rigify_off):
    from addon.blender import retarget_ops

    bpy = blender
    frames, positions = walk
    obj = _make_rig(bpy, kind)
    bone_map = retarget_ops.auto_map(obj)
    assert set(rt.REQUIRED_ROLES) <= set(bone_map), bone_map
    if kind == "rigify":
        assert bone_map["l_upper_arm"] == "upper_arm_fk.L" and bone_map["r_shin"] == "shin_fk.R"
    else:
        assert len(bone_map) == len(rt.ROLES), bone_map
    # directions: without the foot lock, every mapped bone points along its fitted segment
    free = retarget_ops.retarget(bpy.context.scene, obj, positions, frames, 25.0, bone_map,
                                 rt.RetargetSettings(foot_lock=False), "free")
    errs = _direction_errors(bpy, obj, bone_map, frames, positions, kind == "rigify")
    assert max(errs.values()) < 5.0, errs
    assert max(v for r, v in errs.items() if not r.startswith(("torso", "hips"))) < 0.1, errs  # bone by bone: exact
    if kind == "rigify":
        for b in rt.RIGIFY_IK_FK_BONES:
            assert obj.pose.bones[b]["IK_FK"] == pytest.approx(rt.RIGIFY_FK)
    # the foot lock: a new action (the first kept), feet held still and on the floor in planted frames
    action = retarget_ops.retarget(bpy.context.scene, obj, positions, frames, 25.0, bone_map, rt.RetargetSettings(),
                                   "locked")
    assert obj.animation_data.action == action and free.use_fake_user and bpy.data.actions.get("free") is not None
    rest = retarget_ops.rest_rig(obj, bone_map)
    planted = action["spacetime_planted"].to_dict()
    assert sum(len(v) for v in planted.values()) >= 2, planted  # a walk plants each foot at least once in 2.4 s
    worst_slide, worst_floor = 0.0, 0.0
    for s, runs in planted.items():
        shin = bone_map[f"{s}_shin"]
        for first, last in runs:
            ankles = np.array([_world_bones(bpy, obj, [shin], f)[shin][1] for f in range(first, last + 1)])
            worst_slide = max(worst_slide, np.linalg.norm(ankles - ankles.mean(axis=0), axis=1).max())
            worst_floor = max(worst_floor, np.abs(ankles[:, 2] - rest.ankle_floor_height).max())
    # the brief's bound is 1 cm; the leg solve is exact (without the lock this walk's planted ankles slide up to
    # 12 mm and sit up to 29 mm off the floor on these rigs)
    assert worst_slide < 0.002 and worst_floor < 0.002, (worst_slide, worst_floor)
    # with the lock, the arms still follow; the legs stay close to the fit
    errs = _direction_errors(bpy, obj, bone_map, frames, positions, kind == "rigify")
    assert max(v for r, v in errs.items() if "arm" in r) < 5.0 and max(errs.values()) < 10.0, errs
    # the root moves with the fitted pelvis, scaled by the legs' ratio
    hips = bone_map["hips"]
    travel = _world_bones(bpy, obj, [hips], frames[-1])[hips][0] - _world_bones(bpy, obj, [hips], frames[0])[hips][0]
    fitted = positions[-1, J["pelvis"]] - positions[0, J["pelvis"]]
    assert np.linalg.norm(travel[:2] - action["spacetime_scale"] * fitted[:2]) < 0.02 and np.linalg.norm(fitted[:2]) > 0.5
    # the FBX of the retargeted rig re-imports with the same bones at the same places
    from addon.blender.retarget_ops import export_rig

    fbx = tmp_path / f"{kind}.fbx"
    export_rig(obj, fbx, "fbx")
    check = [bone_map[r] for r in ("hips", "l_upper_arm", "r_forearm", "l_shin", "r_thigh", "neck") if r in bone_map]
    sample = [int(frames[0]), int(frames[25]), int(frames[-1])]
    before = {f: _world_bones(bpy, obj, check, f) for f in sample}
    names = {o.name for o in bpy.data.objects}
    bpy.ops.import_scene.fbx(filepath=str(fbx))
    imported = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.name not in names)
    # FBX keeps times, not frame numbers: the importer starts the take where it likes (measured: one frame on)
    shift = int(round(imported.animation_data.action.frame_range[0])) - int(frames[0])
    assert shift in (0, 1)
    for f in sample:
        after = _world_bones(bpy, imported, check, f + shift)
        for b in check:
            assert np.linalg.norm(after[b][0] - before[f][b][0]) < 0.01, (kind, f, b)


def test_in_place_keeps_the_root_over_its_rest(blender, walk):
    from addon.blender import retarget_ops

    bpy = blender
    frames, positions = walk
    obj = _make_rig(bpy, "apose")
    bone_map = retarget_ops.auto_map(obj)
    retarget_ops.retarget(bpy.context.scene, obj, positions, frames, 25.0, bone_map,
                          rt.RetargetSettings(in_place=True), "in place")
    heads = np.array([_world_bones(bpy, obj, ["Pelvis"], f)["Pelvis"][0] for f in frames[::5]])
    fitted = positions[::5, J["pelvis"]]
    assert np.abs(heads[:, :2]).max() < 0.08  # the pelvis sways about the rest, it does not walk off
    assert np.ptp(fitted[:, :2], axis=0).max() > 0.5
    # without the floor: the point between the target's thighs at the fitted hip joints' height, scaled (the fitted
    # pelvis joint sits about 12 cm higher, and the character used to float by as much)
    action = retarget_ops.retarget(bpy.context.scene, obj, positions, frames, 25.0, bone_map,
                                   rt.RetargetSettings(in_place=True, feet_on_floor=False, foot_lock=False), "free")
    thighs = [bone_map["l_thigh"], bone_map["r_thigh"]]
    between = np.array([np.mean([b[0] for b in _world_bones(bpy, obj, thighs, f).values()], axis=0) for f in frames[::5]])
    fitted_hips = 0.5 * (positions[::5, J["l_hip"]] + positions[::5, J["r_hip"]])
    assert np.abs(between[:, 2] - action["spacetime_scale"] * fitted_hips[:, 2]).max() < 0.01
    assert np.abs(positions[::5, J["pelvis"], 2] - fitted_hips[:, 2]).mean() > 0.05  # the two points do differ


def test_bone_names_of_the_common_rigs():
    cases = {
        "mixamorig:LeftArm": ("l", "arm"), "mixamorig:RightUpLeg": ("r", "upleg"), "upperarm_l": ("l", "upperarm"),
        "thigh_r": ("r", "thigh"), "arm.L": ("l", "arm"), "L_UpperArm": ("l", "upperarm"),
        "Left_Upper_Arm": ("l", "upperarm"), "LeftLeg": ("l", "leg"), "DEF-forearm.R": ("r", "forearm"),
        "pelvis": (None, "pelvis"), "Hips": (None, "hips"), "calf_l": ("l", "calf"),
    }
    for name, want in cases.items():
        assert rt.split_name(name) == want, name
    unreal = {"root": None, "pelvis": "root", "spine_01": "pelvis", "spine_02": "spine_01", "neck_01": "spine_02",
              "head": "neck_01", "clavicle_l": "spine_02", "upperarm_l": "clavicle_l", "lowerarm_l": "upperarm_l",
              "hand_l": "lowerarm_l", "clavicle_r": "spine_02", "upperarm_r": "clavicle_r", "lowerarm_r": "upperarm_r",
              "thigh_l": "pelvis", "calf_l": "thigh_l", "foot_l": "calf_l", "thigh_r": "pelvis", "calf_r": "thigh_r"}
    m = rt.find_bone_map(unreal)
    assert m["hips"] == "pelvis" and m["spine"] == "spine_01" and m["l_forearm"] == "lowerarm_l" and m["r_shin"] == "calf_r"
    cmu = {"Hips": None, "LowerBack": "Hips", "Spine": "LowerBack", "Spine1": "Spine", "Neck": "Spine1",
           "LeftShoulder": "Spine1", "LeftArm": "LeftShoulder", "LeftForeArm": "LeftArm", "RightShoulder": "Spine1",
           "RightArm": "RightShoulder", "RightForeArm": "RightArm", "LHipJoint": "Hips", "LeftUpLeg": "LHipJoint",
           "LeftLeg": "LeftUpLeg", "RHipJoint": "Hips", "RightUpLeg": "RHipJoint", "RightLeg": "RightUpLeg"}
    m = rt.find_bone_map(cmu)
    assert m["spine"] == "LowerBack" and m["l_thigh"] == "LeftUpLeg" and m["l_shin"] == "LeftLeg" and m["l_upper_arm"] == "LeftArm"
    metarig = {n: None for n in ("spine", "spine.002", "spine.004", "upper_arm.L", "forearm.L", "thigh.L", "shin.L",
                                 "upper_arm.R", "forearm.R", "thigh.R", "shin.R", "shoulder.L", "shoulder.R")}
    assert rt.find_bone_map(metarig) == rt.RIGIFY_METARIG


def test_two_bone_ik_reaches_its_target():
    hip = np.array([[0.0, 0, 1.0]])
    target = np.array([[0.1, -0.2, 0.15]])
    knee = rt.two_bone_ik(hip, target, np.array([[0.0, -1.0, 0.0]]), 0.45, 0.43)
    assert abs(np.linalg.norm(knee - hip) - 0.45) < 1e-9 and abs(np.linalg.norm(target - knee) - 0.43) < 1e-9
    assert knee[0, 1] < -0.1  # on the pole's side


def _save_rig(bpy, kind, path):
    obj = _make_rig(bpy, kind)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    return obj.name


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "addon.cli", "retarget", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def test_cli_retargets_saves_and_exports(blender, result_file, tmp_path):
    bpy = blender
    name = _save_rig(bpy, "mixamo", tmp_path / "rig.blend")
    out, glb, preset = tmp_path / "out.blend", tmp_path / "out.glb", tmp_path / "map.json"
    from addon.blender import retarget_ops

    rt.write_map(preset, retarget_ops.auto_map(bpy.data.objects[name]))
    done = _cli(result_file, "--target", tmp_path / "rig.blend", "--armature", name, "--player", "3", "--out", out,
                "--export", glb, "--map", preset)
    assert done.returncode == 0, done.stderr
    assert out.is_file() and glb.is_file() and "wrote" in done.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    obj = bpy.data.objects[name]
    assert obj.animation_data.action.name == f"Player 3 -> {name}"
    # the saved action plays the fit: the left forearm along the fitted one
    track = json.loads(result_file.read_text())["players"]["3"]
    P = np.array(track["positions"])[10]
    world = _world_bones(bpy, obj, ["mixamorig:LeftForeArm"], 11)["mixamorig:LeftForeArm"]
    assert _angle(world[1] - world[0], P[J["l_wrist"]] - P[J["l_elbow"]]) < 5.0


def test_cli_bad_input_is_one_line_and_writes_nothing(blender, result_file, tmp_path):
    bpy = blender
    name = _save_rig(bpy, "apose", tmp_path / "rig.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    _build(bpy, "Blob", {"a": (np.zeros(3), np.array([0, 0, 1.0]), None, 0.0), "b": (np.array([0, 0, 1.0]), np.array([0, 0, 2.0]), "a", 0.0)})
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "blob.blend"), copy=True)
    (tmp_path / "empty.blend").write_bytes(b"")
    out = tmp_path / "out.blend"
    cases = [
        ("--target", tmp_path / "rig.blend", "--armature", "Nope", "--player", "3"),
        ("--target", tmp_path / "missing.blend", "--armature", name, "--player", "3"),
        ("--target", tmp_path / "rig.blend", "--armature", name, "--player", "9"),
        ("--target", tmp_path / "blob.blend", "--armature", "Blob", "--player", "3"),
        ("--target", tmp_path / "empty.blend", "--armature", name, "--player", "3"),
        ("--target", tmp_path / "rig.blend", "--armature", name, "--player", "3", "--map", tmp_path / "missing.json"),
    ]
    expect = ["no armature 'Nope'", "does not exist", "no player '9'", "no bone found for", "Blender cannot open it",
              "bone map"]
    for args, words in zip(cases, expect):
        done = _cli(result_file, *args, "--out", out, "--export", tmp_path / "out.fbx")
        assert done.returncode == 2, (args, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0], done.stderr
        assert not out.exists() and not (tmp_path / "out.fbx").exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_operator_and_map_preset(blender, walk, tmp_path):
    """The panel's path: a fitted player armature (keyed from a result), a target, one operator."""
    from addon.blender import armature, retarget_ops

    bpy = blender
    frames, positions = walk
    (player,) = armature.players_from_result(bpy.context.scene, JointsFile({"3": PlayerTrack(frames, positions)}))
    target = _make_rig(bpy, "mixamo")
    props = bpy.context.scene.spacetime
    props.retarget_source, props.retarget_target = player, target
    assert bpy.ops.spacetime.retarget_find_map() == {"FINISHED"}
    pairs = {p.role: p.bone for p in props.retarget_map}
    assert pairs["l_thigh"] == "mixamorig:LeftUpLeg"
    # edit the map (no clavicles), save it, clear, load it back
    for p in props.retarget_map:
        if p.role.endswith("clavicle"):
            p.bone = ""
    assert bpy.ops.spacetime.retarget_save_map(filepath=str(tmp_path / "map.json")) == {"FINISHED"}
    props.retarget_map.clear()
    assert bpy.ops.spacetime.retarget_load_map(filepath=str(tmp_path / "map.json")) == {"FINISHED"}
    assert "l_clavicle" not in retarget_ops.map_from_props(props) and len(retarget_ops.map_from_props(props)) == 11
    assert bpy.ops.spacetime.retarget() == {"FINISHED"}
    action = target.animation_data.action
    assert action.name == f"{player.name} -> {target.name}"
    k = 30
    world = _world_bones(bpy, target, ["mixamorig:RightArm"], frames[k])["mixamorig:RightArm"]
    assert _angle(world[1] - world[0], positions[k, J["r_elbow"]] - positions[k, J["r_shoulder"]]) < 5.0
    # a second run: a new action, the first kept
    assert bpy.ops.spacetime.retarget() == {"FINISHED"}
    assert target.animation_data.action != action and action.use_fake_user
