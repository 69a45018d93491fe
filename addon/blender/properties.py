"""Data the add-on keeps on the scene and on cameras (saved with the .blend).

The Estimate panel's parameters are generated from the fields of
:class:`~addon.core.estimate.settings.EstimateSettings` marked for the panel: their defaults, ranges, help and the
paper's values are the core's (:func:`estimate_properties`), and :func:`panel_settings` reads them back.
"""
from dataclasses import replace

import bpy

from ..core.capture.format import MAX_PLAYER_ID
from ..core.estimate.settings import EstimateSettings, specs
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)


def panel_fields() -> list[tuple]:
    """(field, Spec) of the EstimateSettings fields the Estimate panel shows, in order."""
    return [(f, spec) for f, spec in specs() if spec.panel]


def _round_to_odd(name: str):
    """An update callback that moves an even value of ``name`` to the next odd one (down at the top of its range):
    a property cannot hold only odd numbers by itself."""

    def update(self, _context):
        value = getattr(self, name)
        if value % 2 == 0:
            setattr(self, name, value + 1 if value + 1 <= type(self).bl_rna.properties[name].hard_max else value - 1)

    return update


def estimate_properties() -> dict:
    """{name: bpy property} of the panel's fields of EstimateSettings, from their metadata."""
    defaults = EstimateSettings()
    out = {}
    for f, spec in panel_fields():
        default = getattr(defaults, f.name)
        description = spec.help[0].upper() + spec.help[1:]
        if spec.has_paper and spec.weight and "Table I" not in spec.help:
            description += f"; Table I: {spec.paper:g}"
        common = {"name": spec.panel, "description": description, "default": default}
        if spec.kind == "int":
            out[f.name] = IntProperty(min=int(spec.low), max=int(spec.high), **common,
                                      **({"update": _round_to_odd(f.name), "step": 2} if spec.odd else {}))
        elif spec.kind == "float":
            out[f.name] = FloatProperty(min=spec.low, max=spec.high, **common)
        elif spec.kind == "bool":
            out[f.name] = BoolProperty(**common)
        elif spec.kind == "choice":
            out[f.name] = EnumProperty(items=[(c, c.capitalize(), "") for c in spec.choices], **common)
        else:
            raise TypeError(f"EstimateSettings.{f.name}: a {spec.kind} field has no panel property")
    return out


def panel_settings(props, **given) -> EstimateSettings:
    """The EstimateSettings the panel shows (``given``: the fields it does not, e.g. the players and stages),
    validated: an error names the panel's label and the range."""
    labels = {f.name: spec.panel for f, spec in panel_fields()}
    shown = {f.name: _typed(getattr(props, f.name), spec.kind) for f, spec in panel_fields()}
    return replace(EstimateSettings(), **shown, **given).validate(name_of=lambda name: labels.get(name, name))


def _typed(value, kind: str):
    # Blender keeps floats in single precision: 7 significant digits give back the number set (0.05, not
    # 0.0500000007), so that the panel fits with the numbers the command line fits with
    return float(f"{value:.7g}") if kind == "float" else value


def show_settings(props, settings: EstimateSettings) -> None:
    """Put the panel's fields of ``settings`` on the panel."""
    for f, _spec in panel_fields():
        setattr(props, f.name, getattr(settings, f.name))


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
    player_id: IntProperty(name="Id", min=1, max=MAX_PLAYER_ID, default=1, description="Player id in the capture")
    mask_label: IntProperty(name="Mask label", min=1, max=MAX_PLAYER_ID, default=1,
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
    # the Estimate panel's parameters (window, weights, iterations...) are added below, from EstimateSettings
    result_path: StringProperty(name="Result", subtype="FILE_PATH", description="result.json of the fitted players")
    show_overlay: BoolProperty(name="Skeleton Overlay", default=True,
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
    retarget_in_place: BoolProperty(name="In Place", default=False,
                                    description="No horizontal root motion (the character stays put)")
    retarget_foot_lock: BoolProperty(name="Foot Lock", default=True,
                                     description="Pin the feet where the fit shows them planted (no sliding)")
    retarget_feet_on_floor: BoolProperty(name="Feet on Floor", default=True,
                                         description="Offset the motion so that planted feet touch z = 0")
    retarget_contact_speed: FloatProperty(name="Contact Speed", default=0.15, min=0.01, max=2.0, unit="VELOCITY",
                                          description="An ankle slower than this (m/s) near its lowest is planted")


SpacetimeSceneProps.__annotations__.update(estimate_properties())  # read when the class registers

CLASSES = (SpacetimeCameraProps, SpacetimePlayer, SpacetimeBonePair, SpacetimeSceneProps)


def register_properties():
    bpy.types.Camera.spacetime = PointerProperty(type=SpacetimeCameraProps)
    bpy.types.Scene.spacetime = PointerProperty(type=SpacetimeSceneProps)


def unregister_properties():
    del bpy.types.Scene.spacetime
    del bpy.types.Camera.spacetime
