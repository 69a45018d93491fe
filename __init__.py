"""Space-Time Pose extension entry point: Blender loads this package (as bl_ext.<repo>.spacetime_pose)."""
from .addon import register, unregister  # noqa: F401
