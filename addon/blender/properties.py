"""Data the add-on keeps on the scene and on cameras (saved with the .blend)."""
import bpy

from ..core.estimate.consistency import ConsistencyWeights
from ..core.estimate.optimise import OptimiseSettings
from bpy.props import (CollectionProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)


_C, _O = ConsistencyWeights(), OptimiseSettings()  # the defaults shown are the core's


class SpacetimeCameraProps(bpy.types.PropertyGroup):
    capture_name: StringProperty(name="Capture name", description="Camera name in the capture folder (masks/<name>/)")
    width: IntProperty(name="Width", min=0, description="Image width in pixels of this camera (0: the scene's)")
    height: IntProperty(name="Height", min=0, description="Image height in pixels of this camera (0: the scene's)")
    pixel_aspect_x: FloatProperty(name="Pixel aspect X", default=1.0, min=1e-3)
    pixel_aspect_y: FloatProperty(name="Pixel aspect Y", default=1.0, min=1e-3)
    skew: FloatProperty(name="Skew", default=0.0, description="K[0][1] of the calibration (Blender cannot draw it)")
    distortion: FloatVectorProperty(name="Distortion", size=5, default=(0.0,) * 5,
                                    description="OpenCV k1, k2, p1, p2, k3 (kept for export; Blender draws the undistorted view)")
    mask_directory: StringProperty(name="Masks", subtype="DIR_PATH",
                                   description="Folder of label PNGs, one per frame (000001.png ...)")
    footage_path: StringProperty(name="Footage", subtype="FILE_PATH",
                                 description="Colour video (.mp4) or folder of frame PNGs")


class SpacetimePlayer(bpy.types.PropertyGroup):
    # ``name`` comes with PropertyGroup
    player_id: IntProperty(name="Id", min=1, max=65534, default=1, description="Player id in the capture")
    mask_label: IntProperty(name="Mask label", min=1, max=65534, default=1,
                            description="Pixel value of this player in the masks")
    color: FloatVectorProperty(name="Colour", subtype="COLOR", size=4, min=0.0, max=1.0, default=(0.9, 0.3, 0.2, 1.0))


class SpacetimeBonePair(bpy.types.PropertyGroup):
    # ``name``: the role's label, shown in the list
    role: StringProperty(name="Role", description="Fitted segment this bone plays (addon.core.results.retarget.ROLES)")
    bone: StringProperty(name="Bone", description="The target armature's bone for this role (empty: not retargeted)")


def _is_armature(_self, obj):
    return obj.type == "ARMATURE"


class SpacetimeSceneProps(bpy.types.PropertyGroup):
    capture_path: StringProperty(name="Capture", subtype="DIR_PATH", description="Capture folder (capture.json, masks/, footage/)")
    database_path: StringProperty(name="Database", subtype="DIR_PATH",
                                  description="Pose database folder (.stpdb); empty: the default database of the add-on")
    window: IntProperty(name="Window", default=5, min=1, max=15,
                        description="Frames in the space-time window of eq. 1 (1: the single-frame match of Germann et al. 2010)")
    hypotheses: IntProperty(name="Hypotheses", default=2, min=1, max=6, description="Database hypotheses kept per camera")
    # eq. 2 (consistency) and eq. 4 (optimisation): the shipped weights by default; Load Weights sets a file's or Table I
    c_t: FloatProperty(name="E_t", default=_C.t, min=0.0, description="Eq. 2: triangulation error of the chosen combination")
    c_db: FloatProperty(name="E_DB", default=_C.db, min=0.0, description="Eq. 2: database prior (eq. 3)")
    c_motion: FloatProperty(name="Motion", default=_C.motion, min=0.0, description="Eq. 2: motion between frames")
    c_heading: FloatProperty(name="Heading", default=_C.heading, min=0.0,
                             description="Eq. 2: a moving player faces where he goes")
    w_s: FloatProperty(name="w_s", default=_O.w_s, min=0.0, description="Eq. 4: silhouette distance term (eq. 5); Table I: 9")
    w_f: FloatProperty(name="w_f", default=_O.w_f, min=0.0, description="Eq. 4: silhouette filling term (eq. 6); Table I: 15")
    w_db: FloatProperty(name="w_DB", default=_O.w_db, min=0.0, description="Eq. 4: database prior (eq. 3); Table I: 0.05")
    w_rot: FloatProperty(name="w_rot", default=_O.w_rot, min=0.0, description="Eq. 4: angle smoothness (eq. 7); Table I: 0.1")
    w_p: FloatProperty(name="w_p", default=_O.w_p, min=0.0, description="Eq. 4: root position smoothness (eq. 8); Table I: 1")
    w_l: FloatProperty(name="w_l", default=_O.w_l, min=0.0, description="Eq. 4: bone length constancy (eq. 9); Table I: 1")
    iterations: IntProperty(name="Iterations", default=_O.iterations, min=0, max=100,
                            description="Levenberg-Marquardt iterations of the optimisation over the whole sequence")
    result_path: StringProperty(name="Result", subtype="FILE_PATH", description="result.json of the fitted players")
    show_overlay: bpy.props.BoolProperty(name="Skeleton Overlay", default=True,
                                         description="Draw the result's skeletons in the viewport at the current frame "
                                                     "(look through a camera to see them over its footage)")
    players: CollectionProperty(type=SpacetimePlayer)
    active_player: IntProperty(name="Active player", default=0)
    # Retarget (Export section)
    retarget_source: PointerProperty(name="Fitted player", type=bpy.types.Object, poll=_is_armature,
                                     description="The fitted player armature whose motion is retargeted")
    retarget_target: PointerProperty(name="Target", type=bpy.types.Object, poll=_is_armature,
                                     description="Your character's armature (Rigify, Mixamo, Unreal-style, CMU...)")
    retarget_map: CollectionProperty(type=SpacetimeBonePair)
    retarget_map_active: IntProperty(name="Active bone pair", default=0)
    retarget_map_for: StringProperty(name="Map for", description="The armature the bone map was found for")
    retarget_in_place: bpy.props.BoolProperty(name="In Place", default=False,
                                              description="No horizontal root motion (the character stays put)")
    retarget_foot_lock: bpy.props.BoolProperty(name="Foot Lock", default=True,
                                               description="Pin the feet where the fit shows them planted (no sliding)")
    retarget_feet_on_floor: bpy.props.BoolProperty(name="Feet on Floor", default=True,
                                                   description="Offset the motion so that planted feet touch z = 0")
    retarget_contact_speed: FloatProperty(name="Contact Speed", default=0.15, min=0.01, max=2.0, unit="VELOCITY",
                                          description="An ankle slower than this (m/s) near its lowest is planted")


CLASSES = (SpacetimeCameraProps, SpacetimePlayer, SpacetimeBonePair, SpacetimeSceneProps)


def register_properties():
    bpy.types.Camera.spacetime = PointerProperty(type=SpacetimeCameraProps)
    bpy.types.Scene.spacetime = PointerProperty(type=SpacetimeSceneProps)


def unregister_properties():
    del bpy.types.Scene.spacetime
    del bpy.types.Camera.spacetime
