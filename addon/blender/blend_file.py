"""A capture and a result as a .blend file: the headless commands' way to hand a fit to Blender.

A headless command imports it with :func:`addon.blender_env.import_blender_layer` (bpy first, Ctrl-C held).
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy

from ..blender_env import blender_chatter_muted, interrupts_between_steps, interrupts_deferred
from ..core.atomic import atomic_path
from ..core.errors import SpacetimeError
from . import register, unregister
from .estimate_ops import load_result


def write_blend(capture: Path, result: Path, blend: Path) -> Path:
    """A .blend with the capture's cameras (footage, masks) and the result's keyed armatures, saved atomically."""
    capture = Path(capture).resolve()  # a relative path would be kept relative to the working directory
    with interrupts_between_steps() as checkpoint:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        checkpoint()
        register()
        try:
            with blender_chatter_muted():
                checkpoint()
                if bpy.ops.spacetime.import_capture(directory=str(capture)) != {"FINISHED"}:
                    checkpoint()  # an interrupt cancels the operator: report the interrupt, not the import
                    raise SpacetimeError(f"could not import {capture} into Blender")
                checkpoint()
                load_result(bpy.context.scene, Path(result).resolve())
                checkpoint()
                with atomic_path(blend) as tmp:
                    os.unlink(tmp)  # Blender writes a fresh file: no .blend1 backup of the empty placeholder
                    with interrupts_deferred():
                        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, copy=True)
                    checkpoint()  # interrupted while saving: the temporary goes, the previous .blend stays
        finally:
            unregister()
    return blend
