"""The 3D view sidebar tab "Space-Time Pose", in the order of the method."""
import bpy

from . import scene_io
from .properties import panel_fields


class SPACETIME_UL_players(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "color", text="")
        row.prop(item, "name", text="", emboss=False)
        row.prop(item, "player_id", text="Id")
        row.prop(item, "mask_label", text="Label")


class _SidebarPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Space-Time Pose"


class SPACETIME_PT_capture(_SidebarPanel, bpy.types.Panel):
    bl_label = "Capture"
    bl_idname = "SPACETIME_PT_capture"

    def draw(self, context):
        layout = self.layout
        props = context.scene.spacetime
        layout.prop(props, "capture_path")
        layout.operator("spacetime.capture_from_footage", icon="FILE_MOVIE")
        row = layout.row(align=True)
        row.operator("spacetime.import_capture", icon="IMPORT")
        row.operator("spacetime.export_capture", icon="EXPORT")
        row = layout.row(align=True)
        row.operator("spacetime.import_calibration", icon="CAMERA_DATA")
        row.operator("spacetime.export_calibration", text="Export Calibration")
        layout.operator("spacetime.check_capture", icon="CHECKMARK")

        cams = scene_io.scene_cameras(context.scene)
        box = layout.box()
        box.label(text=f"Cameras ({len(cams)})")
        for obj in cams:
            p = obj.data.spacetime
            row = box.row()
            row.label(text=obj.name, icon="OUTLINER_OB_CAMERA")
            row.label(text=f"{p.width}x{p.height}" if p.width else "scene size")
            row.label(text="masks" if p.mask_directory else "no masks", icon="CHECKMARK" if p.mask_directory else "ERROR")
            row.label(text="footage" if p.footage_path else "no footage")
        active = context.active_object
        if active is not None and active.type == "CAMERA":
            col = box.column()
            col.label(text=f"Active camera: {active.name}")
            col.prop(active.data.spacetime, "capture_name")
            col.prop(active.data.spacetime, "mask_directory")
            col.prop(active.data.spacetime, "footage_path")

        layout.label(text="Players")
        row = layout.row()
        row.template_list("SPACETIME_UL_players", "", props, "players", props, "active_player", rows=3)
        col = row.column(align=True)
        col.operator("spacetime.player_add", icon="ADD", text="")
        col.operator("spacetime.player_remove", icon="REMOVE", text="")


class SPACETIME_PT_database(_SidebarPanel, bpy.types.Panel):
    bl_label = "Database"
    bl_idname = "SPACETIME_PT_database"

    def draw(self, context):
        from .database_ops import database_path, database_summary

        layout = self.layout
        layout.prop(context.scene.spacetime, "database_path")
        path = database_path(context)
        layout.label(text=path.name, icon="FILE_FOLDER")
        layout.label(text=database_summary(path))
        row = layout.row(align=True)
        row.operator("spacetime.build_database", icon="RENDER_RESULT", text="Build (shipped clips)")
        row.operator("spacetime.build_database", text="From BVH Files...").choose_files = True
        layout.operator("spacetime.add_poses_to_database", icon="ADD")


class SPACETIME_PT_estimate(_SidebarPanel, bpy.types.Panel):
    bl_label = "Estimate"
    bl_idname = "SPACETIME_PT_estimate"

    def draw(self, context):
        layout = self.layout
        layout.operator("spacetime.estimate", icon="PLAY").stages = "ALL"
        row = layout.row(align=True)
        row.operator("spacetime.estimate", text="Initial").stages = "INITIAL"
        row.operator("spacetime.estimate", text="+ Consistency").stages = "CONSISTENT"
        layout.operator("spacetime.load_result", icon="FILE_FOLDER")
        props = context.scene.spacetime
        box = layout.box()
        for stage, title in (("initial", "Parameters"), ("consistency", "Consistency (eq. 2)"),
                             ("optimise", "Optimisation (eq. 4)")):
            box.label(text=title)
            col = box.column(align=True)
            names = [f.name for f, spec in panel_fields() if spec.stage == stage]
            for pair in zip(names[::2], names[1::2] + [None]):  # two to a row
                row = col.row(align=True)
                for name in filter(None, pair):
                    row.prop(props, name)
        row = box.row(align=True)
        row.operator("spacetime.load_weights", text="Load Weights", icon="FILE_FOLDER")
        row.operator("spacetime.save_weights", text="Save Weights", icon="FILE_TICK")
        row = box.row(align=True)
        row.operator("spacetime.load_weights", text="Shipped").preset = "default"
        row.operator("spacetime.load_weights", text="Table I").preset = "paper"


class SPACETIME_PT_export(_SidebarPanel, bpy.types.Panel):
    bl_label = "Export"
    bl_idname = "SPACETIME_PT_export"

    def draw(self, context):
        self.layout.operator("spacetime.export_players", icon="EXPORT")
        self.layout.operator("spacetime.billboard_preview", icon="IMAGE_PLANE")


class SPACETIME_PT_review(_SidebarPanel, bpy.types.Panel):
    bl_label = "Review"
    bl_idname = "SPACETIME_PT_review"

    def draw(self, context):
        layout = self.layout
        props = context.scene.spacetime
        layout.prop(props, "result_path")
        player = props.players[props.active_player].player_id if 0 <= props.active_player < len(props.players) else 1
        layout.label(text=f"Player {player}, from frame {context.scene.frame_current} to the segment's end:")
        row = layout.row(align=True)
        for limbs, text in (("ARMS", "Flip Arms"), ("LEGS", "Flip Legs")):
            op = row.operator("spacetime.flip_limbs", text=text)
            op.filepath, op.player, op.limbs = props.result_path, str(player), limbs
        layout.operator("spacetime.reoptimise_segment", icon="FILE_REFRESH").player = str(player)
        layout.operator("spacetime.overlays", icon="IMAGE_DATA")
        layout.prop(props, "show_overlay", icon="OVERLAY")
        op = layout.operator("spacetime.relabel_player", icon="SORTBYEXT")
        op.source = player
        armatures = [o for o in bpy.data.objects if o.type == "ARMATURE" and o.get("spacetime_player")]
        for obj in armatures:
            action = obj.animation_data.action.name if obj.animation_data and obj.animation_data.action else "no action"
            layout.label(text=f"{obj.name}: {action}", icon="ARMATURE_DATA")


class SPACETIME_UL_bone_map(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.label(text=item.name)
        target = context.scene.spacetime.retarget_target
        if target is not None and target.type == "ARMATURE":
            row.prop_search(item, "bone", target.data, "bones", text="")
        else:
            row.prop(item, "bone", text="")


class SPACETIME_PT_retarget(_SidebarPanel, bpy.types.Panel):
    bl_label = "Retarget"
    bl_idname = "SPACETIME_PT_retarget"
    bl_parent_id = "SPACETIME_PT_export"

    def draw(self, context):
        layout = self.layout
        props = context.scene.spacetime
        layout.prop(props, "retarget_source")
        layout.prop(props, "retarget_target")
        row = layout.row(align=True)
        row.prop(props, "retarget_in_place")
        row.prop(props, "retarget_foot_lock")
        row.prop(props, "retarget_feet_on_floor")
        layout.prop(props, "retarget_contact_speed")
        row = layout.row(align=True)
        row.operator("spacetime.retarget_find_map", icon="VIEWZOOM")
        row.operator("spacetime.retarget_load_map", text="", icon="FILE_FOLDER")
        row.operator("spacetime.retarget_save_map", text="", icon="FILE_TICK")
        if len(props.retarget_map):
            layout.label(text=f"Bone map of {props.retarget_map_for}:")
            layout.template_list("SPACETIME_UL_bone_map", "", props, "retarget_map", props, "retarget_map_active", rows=6)
        layout.operator("spacetime.retarget", icon="ARMATURE_DATA")


CLASSES = (SPACETIME_UL_players, SPACETIME_PT_capture, SPACETIME_PT_database, SPACETIME_PT_estimate,
           SPACETIME_PT_review, SPACETIME_PT_export, SPACETIME_UL_bone_map, SPACETIME_PT_retarget)
