"""Space-Time Pose: silhouette-based 3D pose of football players (Germann et al., 3DIMPVT 2011).

``addon.core`` is the numeric core and never imports ``bpy``; ``addon.blender``
is the Blender layer over it. Importing this package does not import ``bpy``
either, so the core and the command line work in any Python.
"""

__version__ = "0.1.0"


def register():
    from . import blender

    blender.register()


def unregister():
    from . import blender

    blender.unregister()
