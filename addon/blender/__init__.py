"""Blender layer: properties, operators and panels over ``addon.core``."""
import atexit

import bpy

_registered = False


def _classes() -> tuple:
    # The operators, properties and panels load when the add-on registers, not with this package: the database
    # builder and the command line use single modules of it (the engine, the .blend writer) without them.
    from . import database_ops, estimate_ops, footage_ops, operators, panels, properties, retarget_ops

    return (properties.CLASSES + operators.CLASSES + database_ops.CLASSES + estimate_ops.CLASSES + footage_ops.CLASSES
            + retarget_ops.CLASSES + panels.CLASSES)


def register():
    global _registered
    from . import footage_ops, properties

    for cls in _classes():
        bpy.utils.register_class(cls)
    properties.register_properties()
    footage_ops.register_handlers()
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    from . import footage_ops, properties

    footage_ops.unregister_handlers()
    properties.unregister_properties()
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
    _registered = False


# Measured with the bpy 4.5 module: a process that exits with operator or
# panel classes still registered hangs in Blender's exit. Unregister first.
atexit.register(unregister)
