"""Retarget a fitted player's motion onto a user's armature (Rigify, Mixamo, Unreal-style, CMU, common names).

The math and the bone map are in :mod:`addon.core.results.retarget`; this layer reads the target's rest pose, applies the
solved world rotations bone by bone with Blender's own evaluation of each bone's parents (constraints and
Rigify's MCH chains included: ``convert_space`` from pose to local space after the parents are updated), and keys
them in a new action (``<player> -> <armature>``; the earlier action keeps a fake user). Rigify rigs are keyed on
their FK controls with the IK/FK switches at FK.
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from ..core.results import retarget as rt
from ..core.errors import SpacetimeError
from .modal import reports_errors

ACTION_PROP = "spacetime_retarget"


def bone_parents(obj) -> dict:
    return {b.name: (b.parent.name if b.parent else None) for b in obj.data.bones}


def auto_map(obj) -> dict:
    return rt.find_bone_map(bone_parents(obj))


def rest_rig(obj, bone_map: dict) -> rt.RestRig:
    mw = np.array(obj.matrix_world)
    rot = mw[:3, :3] / np.cbrt(abs(np.linalg.det(mw[:3, :3])))
    heads, tails, orient = {}, {}, {}
    for role, name in bone_map.items():
        b = obj.data.bones[name]
        heads[role] = (mw @ np.r_[np.array(b.head_local), 1.0])[:3]
        tails[role] = (mw @ np.r_[np.array(b.tail_local), 1.0])[:3]
        m = rot @ np.array(b.matrix_local)[:3, :3]
        orient[role] = m / np.linalg.norm(m, axis=0, keepdims=True)
    points = np.array([p for b in obj.data.bones for p in (b.head_local, b.tail_local)])
    lowest = float(((mw[:3, :3] @ points.T).T + mw[:3, 3])[:, 2].min())
    ankle = 0.5 * (tails["l_shin"][2] + tails["r_shin"][2])
    return rt.RestRig(heads, tails, orient, ankle_floor_height=float(ankle - lowest))


def is_rigify(obj) -> bool:
    return all(n in obj.data.bones for n in ("upper_arm_fk.L", "thigh_fk.L", "torso"))


def _set_rotation(pb, quat, previous):
    """Put a rotation on a pose bone in its own rotation mode; returns (channel, values) for keying."""
    if pb.rotation_mode == "QUATERNION":
        if previous is not None and quat.dot(previous) < 0:
            quat.negate()
        pb.rotation_quaternion = quat
        return "rotation_quaternion", tuple(quat)
    if pb.rotation_mode == "AXIS_ANGLE":
        axis, angle = quat.to_axis_angle()
        pb.rotation_axis_angle = (angle, *axis)
        return "rotation_axis_angle", (angle, *axis)
    euler = quat.to_euler(pb.rotation_mode, previous) if previous is not None else quat.to_euler(pb.rotation_mode)
    pb.rotation_euler = euler
    return "rotation_euler", tuple(euler)


def retarget(scene, target, positions: np.ndarray, frames, fps: float, bone_map: dict,
             settings: rt.RetargetSettings, name: str):
    """Key the fitted 15-joint ``positions`` (F, 15, 3) at ``frames`` onto ``target`` in a new action. Returns it."""
    from .armature import key_channels

    rt.check_bone_map(bone_map, target.data.bones, f"armature {target.name}")
    frames = np.asarray(frames, dtype=np.int64)
    if len(frames) < 2:
        raise SpacetimeError(f"the fitted motion has {len(frames)} frame(s): at least 2 are needed to retarget")
    if bpy.context.view_layer.objects.active is not None and bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    rest = rest_rig(target, bone_map)
    solved = rt.solve(positions, fps, rest, bone_map, settings)
    anim = target.animation_data or target.animation_data_create()
    if anim.action is not None:
        anim.action.use_fake_user = True  # the earlier motion stays selectable
    anim.action = None  # solved without animation; the new action is keyed and assigned after
    for pb in target.pose.bones:  # unmapped bones at rest: the solve assumes they are
        pb.location = (0.0, 0.0, 0.0)
        pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
        pb.rotation_euler = (0.0, 0.0, 0.0)
        pb.rotation_axis_angle = (0.0, 0.0, 1.0, 0.0)
        pb.scale = (1.0, 1.0, 1.0)
    switches = [b for b in rt.RIGIFY_IK_FK_BONES if b in target.pose.bones and "IK_FK" in target.pose.bones[b]]
    for b in switches:
        target.pose.bones[b]["IK_FK"] = rt.RIGIFY_FK
    view_layer = bpy.context.view_layer
    view_layer.update()
    mw = Matrix(target.matrix_world)
    mw_inv = mw.inverted()
    levels: dict[int, list[str]] = {}
    for role in bone_map:
        levels.setdefault(rt.role_depth(role, bone_map), []).append(role)
    keys = {role: [] for role in bone_map}
    channel = {}
    root_loc = []
    previous = {role: None for role in bone_map}
    for f in range(len(frames)):
        legs = {}
        for depth in sorted(levels):
            for role in levels[depth]:
                pb = target.pose.bones[bone_map[role]]
                if role in legs:
                    R = legs[role]
                elif role.endswith("_thigh") and settings.foot_lock:
                    hip = np.array(mw @ pb.head)
                    legs[role], legs[f"{role[0]}_shin"] = rt.leg_rotations(solved, rest, role[0], f, hip)
                    R = legs[role]
                else:
                    R = solved.rotations[role][f]
                world = np.eye(4)
                world[:3, :3] = R @ rest.orient[role]
                world[:3, 3] = solved.root_head[f] if role == "hips" else np.array(mw @ pb.head)
                local = mw_inv @ Matrix(world.tolist())
                loc, rot, _scale = local.decompose()
                pose = Matrix.LocRotScale(loc, rot, None)
                basis = target.convert_space(pose_bone=pb, matrix=pose, from_space="POSE", to_space="LOCAL")
                bloc, bquat, _bs = basis.decompose()
                channel[role], values = _set_rotation(pb, bquat, previous[role])
                previous[role] = pb.rotation_euler.copy() if channel[role] == "rotation_euler" else (
                    pb.rotation_quaternion.copy() if channel[role] == "rotation_quaternion" else None)
                keys[role].append(values)
                if role == "hips":
                    pb.location = bloc
                    root_loc.append(tuple(bloc))
            view_layer.update()
    co_frames = frames.astype(np.float64)
    # made and assigned only now: an action assigned before the depsgraph updates above, while still empty, is
    # not evaluated once its F-curves are added (measured with bpy 4.5)
    action = bpy.data.actions.new(name)
    action[ACTION_PROP] = name
    anim.action = action

    def key(path, values, group):
        key_channels(action, target, path, co_frames, values, group)

    for role, values in keys.items():
        bone = bone_map[role]
        key(f'pose.bones["{bone}"].{channel[role]}', values, bone)
    key(f'pose.bones["{bone_map["hips"]}"].location', root_loc, bone_map["hips"])
    for b in switches:  # FK in this action, whatever the rig's switch says elsewhere
        key(f'pose.bones["{b}"]["IK_FK"]', np.full(len(co_frames), rt.RIGIFY_FK), b)
    action["spacetime_planted"] = {s: [[int(frames[r.start]), int(frames[r.stop - 1])] for r in runs]
                                   for s, runs in solved.planted.items()}
    action["spacetime_scale"] = solved.scale
    scene.frame_start, scene.frame_end = int(frames[0]), int(frames[-1])
    scene.frame_set(int(frames[0]))
    return action


def fitted_motion(source):
    """(frames, positions) read back from a fitted player armature over its action's keyed frames."""
    from .armature import armature_joints

    anim = source.animation_data
    if anim is None or anim.action is None:
        raise SpacetimeError(f"{source.name} has no action: fit or load a result first")
    start, end = (int(round(x)) for x in anim.action.frame_range)
    frames = np.arange(start, end + 1)
    current = bpy.context.scene.frame_current
    try:
        return frames, armature_joints(source, frames)
    finally:
        bpy.context.scene.frame_set(current)


def settings_from(props) -> rt.RetargetSettings:
    return rt.RetargetSettings(in_place=props.retarget_in_place, foot_lock=props.retarget_foot_lock,
                               feet_on_floor=props.retarget_feet_on_floor, contact_speed=props.retarget_contact_speed)


def map_from_props(props) -> dict:
    return {p.role: p.bone for p in props.retarget_map if p.bone}


def fill_map_props(props, bone_map: dict) -> None:
    props.retarget_map.clear()
    for role in rt.ROLES:
        item = props.retarget_map.add()
        item.role, item.name, item.bone = role, rt.ROLE_LABELS[role], bone_map.get(role, "")


def export_rig(obj, path: Path, fmt: str) -> None:
    """The retargeted rig (and its meshes) as FBX or glTF through Blender's bundled exporters, written atomically."""
    import addon_utils

    from ..blender_env import interrupts_deferred
    from ..core.atomic import atomic_path

    module = "io_scene_fbx" if fmt == "fbx" else "io_scene_gltf2"
    if not addon_utils.check(module)[1]:
        addon_utils.enable(module, default_set=True)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    for child in obj.children_recursive:
        if child.name in bpy.context.view_layer.objects:
            child.select_set(True)
    bpy.context.view_layer.objects.active = obj
    with atomic_path(Path(path)) as tmp, interrupts_deferred():
        if fmt == "fbx":
            result = bpy.ops.export_scene.fbx(filepath=str(tmp), use_selection=True,
                                              object_types={"ARMATURE", "MESH", "EMPTY"}, bake_anim=True,
                                              bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
                                              add_leaf_bones=False)
        else:
            result = bpy.ops.export_scene.gltf(filepath=str(tmp), export_format="GLB" if fmt == "glb" else "GLTF_SEPARATE",
                                               use_selection=True, export_animation_mode="ACTIVE_ACTIONS")
        if result != {"FINISHED"}:
            raise SpacetimeError(f"the {fmt} export of {obj.name} failed")


def _armature(name):
    obj = bpy.data.objects.get(name) if name else None
    return obj if obj is not None and obj.type == "ARMATURE" else None


class SPACETIME_OT_retarget(bpy.types.Operator):
    """Play the fitted player's motion on the target armature: a new action, rotations relative to its rest pose"""

    bl_idname = "spacetime.retarget"
    bl_label = "Retarget"
    bl_options = {"REGISTER", "UNDO"}

    source: StringProperty(name="Fitted player", description="The fitted player armature (default: the panel's)")
    target: StringProperty(name="Target", description="The armature to key (default: the panel's)")

    @reports_errors
    def execute(self, context):
        from .armature import PLAYER_PROP

        props = context.scene.spacetime
        src = _armature(self.source or (props.retarget_source.name if props.retarget_source else ""))
        tgt = _armature(self.target or (props.retarget_target.name if props.retarget_target else ""))
        if src is None or src.get(PLAYER_PROP) is None:
            raise SpacetimeError("choose a fitted player armature as the source")
        if tgt is None or tgt == src:
            raise SpacetimeError("choose the target armature (another armature in the scene)")
        bone_map = map_from_props(props) if props.retarget_map_for == tgt.name else {}
        if not bone_map:
            bone_map = auto_map(tgt)
            fill_map_props(props, bone_map)
            props.retarget_map_for = tgt.name
        frames, positions = fitted_motion(src)
        fps = context.scene.render.fps / context.scene.render.fps_base
        action = retarget(context.scene, tgt, positions, frames, fps, bone_map, settings_from(props),
                          f"{src.name} -> {tgt.name}")
        self.report({"INFO"}, f"Keyed {action.name} on {tgt.name} ({len(frames)} frames)")
        return {"FINISHED"}


class SPACETIME_OT_retarget_find_map(bpy.types.Operator):
    """Find the bone map of the target armature from its bone names (Rigify, Mixamo, Unreal, CMU, common names)"""

    bl_idname = "spacetime.retarget_find_map"
    bl_label = "Find Bone Map"
    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        props = context.scene.spacetime
        tgt = props.retarget_target
        if tgt is None or tgt.type != "ARMATURE":
            raise SpacetimeError("choose the target armature first")
        bone_map = auto_map(tgt)
        fill_map_props(props, bone_map)
        props.retarget_map_for = tgt.name
        missing = [r for r in rt.REQUIRED_ROLES if r not in bone_map]
        if missing:
            self.report({"WARNING"}, f"no bone found for {', '.join(missing)}: pick them in the list")
        return {"FINISHED"}


class SPACETIME_OT_retarget_save_map(bpy.types.Operator, ExportHelper):
    """Save the bone map as a preset file (JSON)"""

    bl_idname = "spacetime.retarget_save_map"
    bl_label = "Save Bone Map"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @reports_errors
    def execute(self, context):
        rt.write_map(bpy.path.abspath(self.filepath), map_from_props(context.scene.spacetime))
        return {"FINISHED"}


class SPACETIME_OT_retarget_load_map(bpy.types.Operator, ImportHelper):
    """Load a bone map preset file (JSON) for the target armature"""

    bl_idname = "spacetime.retarget_load_map"
    bl_label = "Load Bone Map"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @reports_errors
    def execute(self, context):
        props = context.scene.spacetime
        bone_map = rt.read_map(bpy.path.abspath(self.filepath))
        fill_map_props(props, bone_map)
        props.retarget_map_for = props.retarget_target.name if props.retarget_target else ""
        return {"FINISHED"}


CLASSES = (SPACETIME_OT_retarget, SPACETIME_OT_retarget_find_map, SPACETIME_OT_retarget_save_map,
           SPACETIME_OT_retarget_load_map)
