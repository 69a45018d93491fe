"""Free-viewpoint preview inside Blender: articulated billboards on the player armatures.

For each player armature and each capture camera, one plane per body part is
parented to the part's bone, turned about the bone's axis halfway between that
camera and the render camera (a Locked Track to the capture camera, then one to
the render camera at half influence), and textured by projecting the camera's
footage onto it (UV Project modifier, the capture camera as projector); the
alpha is the player's mask from the same camera. Rendering from a new camera
shows the player from there: the billboard set of the capture camera nearest
to the render camera's viewing direction is shown, the others hidden (the
paper blends the two nearest; showing the nearest is what this preview does).
A plane facing its capture camera looks narrower from a camera at an angle to
it, by the cosine of that angle, and one facing the render camera wider by its
inverse; halfway, a round limb keeps its width (``core.results.billboards``).
"""
from __future__ import annotations

import bpy
import numpy as np

from . import armature

COLLECTION = "Space-Time Pose Billboards"
RENDER_TRACK = "Turn halfway to the render camera"
# part -> (bone it rides on, length along the bone or None for the bone's length)
_PART_BONES = {
    "torso": ("Spine", None), "head": ("Head", 0.22),
    "l_upper_arm": ("LeftArm", None), "l_lower_arm": ("LeftForeArm", None), "l_hand": ("LeftHand", 0.14),
    "r_upper_arm": ("RightArm", None), "r_lower_arm": ("RightForeArm", None), "r_hand": ("RightHand", 0.14),
    "l_upper_leg": ("LeftUpLeg", None), "l_lower_leg": ("LeftLeg", None), "l_foot": ("LeftFoot", 0.14),
    "r_upper_leg": ("RightUpLeg", None), "r_lower_leg": ("RightLeg", None), "r_foot": ("RightFoot", 0.14),
}
_WIDTH = {"torso": 0.42, "head": 0.26, "l_upper_arm": 0.16, "l_lower_arm": 0.14, "l_hand": 0.14,
          "l_upper_leg": 0.22, "l_lower_leg": 0.17, "l_foot": 0.16}


def _width(part: str) -> float:
    return _WIDTH.get(part.replace("r_", "l_"), 0.2)


def _plane(name: str, length: float, width: float):
    mesh = bpy.data.meshes.new(name)
    h = width / 2.0
    # in bone space: Y along the bone, from its head (0) to ``length``; the plane faces +Z
    mesh.from_pydata([(-h, 0.0, 0.0), (h, 0.0, 0.0), (h, length, 0.0), (-h, length, 0.0)], [], [(0, 1, 2, 3)])
    mesh.uv_layers.new(name="UVMap")
    mesh.update()
    return bpy.data.objects.new(name, mesh)


def _material(name: str, footage, mask, player: int):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    mix = nodes.new("ShaderNodeMixShader")
    transparent = nodes.new("ShaderNodeBsdfTransparent")
    emission = nodes.new("ShaderNodeEmission")
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"
    colour = nodes.new("ShaderNodeTexImage")
    colour.image = footage
    colour.extension = "CLIP"
    alpha_tex = nodes.new("ShaderNodeTexImage")
    alpha_tex.image = mask
    alpha_tex.interpolation = "Closest"
    alpha_tex.extension = "CLIP"
    compare = nodes.new("ShaderNodeMath")
    compare.operation = "COMPARE"
    compare.inputs[1].default_value = player / 255.0
    compare.inputs[2].default_value = 0.5 / 255.0
    for tex in (colour, alpha_tex):
        links.new(uv.outputs["UV"], tex.inputs["Vector"])
    links.new(alpha_tex.outputs["Color"], compare.inputs[0])
    links.new(colour.outputs["Color"], emission.inputs["Color"])
    links.new(compare.outputs[0], mix.inputs["Fac"])
    links.new(transparent.outputs[0], mix.inputs[1])
    links.new(emission.outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], out.inputs["Surface"])
    return mat


def build_preview(scene, capture) -> list:
    """Billboard planes for every player armature and capture camera. Returns the created objects."""
    from ..core.capture.format import frame_name
    from .scene_io import collection, scene_cameras

    coll = collection(scene, COLLECTION)
    cams = {o.data.spacetime.capture_name or o.name: o for o in scene_cameras(scene)}
    created = []
    for arm in [o for o in bpy.data.objects if o.type == "ARMATURE" and o.get(armature.PLAYER_PROP)]:
        pid = int(arm[armature.PLAYER_PROP])
        for cam_name, cam_obj in cams.items():
            kind = capture.footage_kind(cam_name)
            if kind == "video":
                footage = bpy.data.images.load(str(capture.root / "footage" / f"{cam_name}.mp4"), check_existing=True)
            elif kind == "images":
                footage = bpy.data.images.load(str(capture.root / "footage" / cam_name / frame_name(capture.frame_start)),
                                               check_existing=True)
                footage.source = "SEQUENCE"
            else:
                continue  # no colour: nothing to project
            mask = bpy.data.images.load(str(capture.root / "masks" / cam_name / frame_name(capture.frame_start)),
                                        check_existing=True)
            mask.source = "SEQUENCE"
            mask.colorspace_settings.name = "Non-Color"
            mat = _material(f"Billboard p{pid} {cam_name}", footage, mask, pid)
            for part, (bone, length) in _PART_BONES.items():
                bone_length = arm.data.bones[bone].length
                plane = _plane(f"BB p{pid} {cam_name} {part}", length or bone_length, _width(part))
                plane["spacetime_billboard_camera"] = cam_name
                plane["spacetime_player"] = str(pid)
                coll.objects.link(plane)
                plane.parent = arm
                plane.parent_type = "BONE"
                plane.parent_bone = bone
                plane.matrix_parent_inverse.identity()
                # a bone-parented child sits at the bone's tail: move it back to the head
                plane.location = (0.0, -bone_length, 0.0)
                # without a render camera yet, the second track faces the capture camera too (show_nearest sets it)
                for target, influence, name in ((cam_obj, 1.0, "Face the capture camera"),
                                                (scene.camera or cam_obj, 0.5, RENDER_TRACK)):
                    track = plane.constraints.new("LOCKED_TRACK")
                    track.name = name
                    track.target = target
                    track.lock_axis = "LOCK_Y"
                    track.track_axis = "TRACK_Z"
                    track.influence = influence
                proj = plane.modifiers.new("Project", "UV_PROJECT")
                proj.uv_layer = "UVMap"
                proj.projector_count = 1
                proj.projectors[0].object = cam_obj
                proj.aspect_x = cam_obj.data.spacetime.width or scene.render.resolution_x
                proj.aspect_y = cam_obj.data.spacetime.height or scene.render.resolution_y
                plane.data.materials.append(mat)
                for slot in plane.material_slots:
                    slot.link = "OBJECT"
                    slot.material = mat
                created.append(plane)
    for mat_user in created:
        for node in mat_user.active_material.node_tree.nodes:
            if node.bl_idname == "ShaderNodeTexImage":
                node.image_user.use_auto_refresh = True
                node.image_user.frame_start = capture.frame_start
                node.image_user.frame_duration = len(capture.frames)
                node.image_user.frame_offset = capture.frame_start - 1 if node.image.source == "SEQUENCE" else -1
    return created


def show_nearest(scene, render_camera, player_centre=None) -> str | None:
    """Show the billboards of the capture camera nearest to the render camera's viewing direction; hide the rest."""
    from .scene_io import scene_cameras

    cams = {o.data.spacetime.capture_name or o.name: o for o in scene_cameras(scene) if o != render_camera}
    if not cams:
        return None
    target = np.array(player_centre) if player_centre is not None else np.zeros(3)
    want = np.array(render_camera.matrix_world.translation) - target
    want /= np.linalg.norm(want)
    best = max(cams, key=lambda n: float(want @ ((np.array(cams[n].matrix_world.translation) - target)
                                                  / np.linalg.norm(np.array(cams[n].matrix_world.translation) - target))))
    for obj in bpy.data.objects:
        if "spacetime_billboard_camera" in obj:
            hidden = obj["spacetime_billboard_camera"] != best
            obj.hide_render = hidden
            obj.hide_viewport = hidden
            if RENDER_TRACK in obj.constraints:
                obj.constraints[RENDER_TRACK].target = render_camera
    return best

