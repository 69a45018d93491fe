"""Blender layer: properties, operators and panels over ``addon.core``."""
import atexit

import bpy

from . import database_ops, estimate_ops, footage_ops, operators, panels, properties, retarget_ops

_CLASSES = (properties.CLASSES + operators.CLASSES + database_ops.CLASSES + estimate_ops.CLASSES + footage_ops.CLASSES
            + retarget_ops.CLASSES + panels.CLASSES)
_registered = False


def register():
    global _registered
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    footage_ops.register_handlers()
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    footage_ops.unregister_handlers()
    properties.unregister_properties()
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
    _registered = False


# Measured with the bpy 4.5 module: a process that exits with operator or
# panel classes still registered hangs in Blender's exit. Unregister first.
atexit.register(unregister)
