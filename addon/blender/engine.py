"""Blender as the skinning and silhouette-rendering engine of the database builder.

* The template becomes a real armature and a mesh with an Armature modifier
  and the MakeHuman vertex groups; poses are set on the pose bones and the
  depsgraph deforms the mesh (linear blend skinning).
* Silhouettes are drawn with the ``gpu`` module into an offscreen buffer
  (Mesa's software OpenGL headless), one flat-shaded draw per view.
"""
from __future__ import annotations

import contextlib
import ctypes.util
import os

import bpy
import mathutils
import numpy as np

from ..core.errors import SpacetimeError
from ..core.skeleton import CMU_SKELETON
from ..core.database.template import Template

ARMATURE_NAME = "SpacetimeTemplateRig"
MESH_NAME = "SpacetimeTemplateBody"


class EngineError(SpacetimeError):
    """Blender cannot skin or render here; the command line reports it without a traceback."""


def check_egl() -> None:
    """Fail clearly where headless OpenGL is missing (a Workbench render would abort the process)."""
    if bpy.app.background and ctypes.util.find_library("EGL") is None and not os.environ.get("DISPLAY"):
        raise EngineError("headless rendering needs EGL (libegl1, libegl-mesa0, libgl1-mesa-dri): run `make setup`")


@contextlib.contextmanager
def edit_mode(obj):
    """Edit an armature's bones: edit mode works on the context's view layer, so the object is linked there for
    the block only, and the user's active object comes back afterwards."""
    view_layer = bpy.context.view_layer
    borrowed = bpy.context.scene.collection.objects.get(obj.name) is None and obj.name not in view_layer.objects
    if borrowed:
        bpy.context.scene.collection.objects.link(obj)
    previous = view_layer.objects.active
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        yield obj.data.edit_bones
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous
        if borrowed:
            bpy.context.scene.collection.objects.unlink(obj)
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"


def basis_matrices(rest: np.ndarray, posed: np.ndarray, parents) -> np.ndarray:
    """Pose-bone basis matrices (..., B, 4, 4) giving armature-space matrices ``posed`` (..., B, 4, 4).

    Blender composes posed_b = posed_parent @ (rest_parent^-1 @ rest_b) @ basis_b; ``rest`` (B, 4, 4) are the
    bones' matrix_local, ``parents`` their parent indices (-1 for a root).
    """
    inv_rest = np.linalg.inv(rest)
    inv_posed = np.linalg.inv(posed)
    basis = np.empty_like(posed)
    for b, p in enumerate(parents):
        if p < 0:
            basis[..., b, :, :] = inv_rest[b] @ posed[..., b, :, :]
        else:
            basis[..., b, :, :] = inv_rest[b] @ rest[p] @ inv_posed[..., p, :, :] @ posed[..., b, :, :]
    return basis


def build_template_objects(template: Template, scene: bpy.types.Scene | None = None):
    """Armature + skinned mesh of the template, linked to ``scene``. Returns (armature, mesh) objects.

    The bones have no parents: each is posed in armature space on its own (:func:`pose_basis`), so a bone can be
    stretched along its axis (a motion's own proportions) without its children inheriting the stretch.
    """
    scene = scene or bpy.context.scene
    arm_data = bpy.data.armatures.new(ARMATURE_NAME)
    arm = bpy.data.objects.new(ARMATURE_NAME, arm_data)
    scene.collection.objects.link(arm)
    with edit_mode(arm) as edit:
        for j, name in enumerate(CMU_SKELETON.joints):
            b = edit.new(name)
            b.head = template.heads[j]
            b.tail = template.tails[j]
            b.roll = template.rolls[j]

    mesh = bpy.data.meshes.new(MESH_NAME)
    mesh.from_pydata(template.vertices.tolist(), [], template.triangles.tolist())
    mesh.update()
    body = bpy.data.objects.new(MESH_NAME, mesh)
    scene.collection.objects.link(body)
    for j, name in enumerate(CMU_SKELETON.joints):
        group = body.vertex_groups.new(name=name)
        idx = np.nonzero(template.weights[:, j] > 0)[0]
        for w in np.unique(template.weights[idx, j]):
            group.add(idx[template.weights[idx, j] == w].tolist(), float(w), "REPLACE")
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mod.use_vertex_groups = True
    mod.use_deform_preserve_volume = False
    body.parent = arm
    return arm, body


def decimated(template: Template, ratio: float) -> Template:
    """The template with fewer triangles (Blender's collapse decimation), skin weights carried over.

    Database silhouettes are 40x32 cells of a body about 80 px tall: a third of the triangles draws the same
    cells (measured: 3 of about 600 silhouette cells differ at ratio 0.3) three times faster.
    """
    scene = bpy.data.scenes.new("SpacetimeDecimate")
    mesh = bpy.data.meshes.new("SpacetimeDecimate")
    mesh.from_pydata(template.vertices.tolist(), [], template.triangles.tolist())
    obj = bpy.data.objects.new("SpacetimeDecimate", mesh)
    scene.collection.objects.link(obj)
    J = template.weights.shape[1]
    try:
        # the weights ride along as colour attributes (collapse decimation interpolates them)
        for start in range(0, J, 4):
            attr = mesh.color_attributes.new(f"w{start}", "FLOAT_COLOR", "POINT")
            block = np.zeros((len(template.vertices), 4), np.float32)
            block[:, :min(4, J - start)] = template.weights[:, start:start + 4]
            attr.data.foreach_set("color", block.ravel())
        mod = obj.modifiers.new("Decimate", "DECIMATE")
        mod.ratio = ratio
        view_layer = scene.view_layers[0]
        view_layer.update()
        evaluated = obj.evaluated_get(view_layer.depsgraph)
        low = evaluated.to_mesh()
        try:
            low.calc_loop_triangles()
            co = np.empty(len(low.vertices) * 3, np.float32)
            low.vertices.foreach_get("co", co)
            tris = np.empty(len(low.loop_triangles) * 3, np.int32)
            low.loop_triangles.foreach_get("vertices", tris)
            weights = np.zeros((len(low.vertices), J), np.float32)
            for start in range(0, J, 4):
                block = np.empty(len(low.vertices) * 4, np.float32)
                low.color_attributes[f"w{start}"].data.foreach_get("color", block)
                weights[:, start:start + 4] = block.reshape(-1, 4)[:, :min(4, J - start)]
        finally:
            evaluated.to_mesh_clear()
    finally:
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(mesh)
        bpy.data.scenes.remove(scene)
    weights = np.maximum(weights, 0.0)
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-9)
    return Template(co.reshape(-1, 3).astype(np.float64), tris.reshape(-1, 3), weights, template.heads, template.tails,
                    template.rolls, template.connected)


def rest_matrices(arm: bpy.types.Object) -> np.ndarray:
    """(J, 4, 4) bones' rest matrices in armature space, CMU order."""
    return np.array([np.array(arm.data.bones[name].matrix_local) for name in CMU_SKELETON.joints])


def pose_basis(rest: np.ndarray, rotations: np.ndarray, heads: np.ndarray, scales: np.ndarray | None = None,
               width: float = 1.0) -> np.ndarray:
    """(J, 4, 4) basis matrices of the engine's parentless bones: bone j turned by ``rotations[j]`` (relative to
    the template's rest), its head at ``heads[j]``, stretched by ``scales[j]`` along its axis and ``width`` across.

    A parentless bone's pose is ``matrix_local @ basis``; the basis is a rotation times the bone-local scale
    (width, scale, width) (Y is the bone axis), which Blender's location/rotation/scale channels hold exactly.
    """
    J = len(rest)
    rest_rot = rest[:, :3, :3]
    basis = np.tile(np.eye(4), (J, 1, 1))
    local = np.einsum("jba,jbc,jcd->jad", rest_rot, rotations, rest_rot)  # rest^T R rest
    stretch = np.stack([np.full(J, width), np.ones(J) if scales is None else np.asarray(scales, float), np.full(J, width)], axis=1)
    basis[:, :3, :3] = local * stretch[:, None, :]
    basis[:, :3, 3] = np.einsum("jba,jb->ja", rest_rot, heads - rest[:, :3, 3])
    return basis


def apply_pose(arm: bpy.types.Object, basis: np.ndarray) -> None:
    """Set all pose bones at once (bones in CMU order); a basis is a rotation times a diagonal bone-local scale."""
    from scipy.spatial.transform import Rotation

    names = [pb.name for pb in arm.pose.bones]
    order = [CMU_SKELETON.index(n) for n in names]
    b = basis[order]
    scale = np.linalg.norm(b[:, :3, :3], axis=1)  # column norms
    quat = Rotation.from_matrix(b[:, :3, :3] / scale[:, None, :]).as_quat()[:, [3, 0, 1, 2]]  # Blender: w, x, y, z
    arm.pose.bones.foreach_set("location", b[:, :3, 3].ravel())
    arm.pose.bones.foreach_set("rotation_quaternion", quat.ravel())
    arm.pose.bones.foreach_set("scale", scale.ravel())
    arm.update_tag()  # foreach_set does not tag the depsgraph, unlike attribute assignment


def evaluated_vertices(body: bpy.types.Object) -> np.ndarray:
    """World positions of the deformed mesh (the depsgraph of the body's own scene, not the context's)."""
    view_layer = body.users_scene[0].view_layers[0]
    view_layer.update()  # evaluates the tagged pose (and creates the depsgraph of a new scene)
    depsgraph = view_layer.depsgraph
    evaluated = body.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
    finally:
        evaluated.to_mesh_clear()
    return co.reshape(-1, 3) @ np.array(body.matrix_world)[:3, :3].T.astype(np.float32) + np.array(body.matrix_world)[:3, 3].astype(np.float32)


class Engine:
    """The template's Blender objects in a scene of their own (the user's scenes are not touched), and a renderer."""

    def __init__(self, template: Template, render_size: int, decimate: float | None = None):
        check_egl()
        self.scene = bpy.data.scenes.new("SpacetimeDatabaseBuild")
        self.template = template
        self.renderer = SilhouetteRenderer(render_size, render_size)
        # the body Blender skins: the template itself, or a decimated copy for fast silhouettes
        self.body_template = decimated(template, decimate) if decimate else template
        self.arm, self.body = build_template_objects(self.body_template, self.scene)
        self.rest = rest_matrices(self.arm)

    def posed_vertices(self, rotations: np.ndarray, heads: np.ndarray, scales: np.ndarray | None = None,
                       width: float = 1.0) -> np.ndarray:
        """World vertices of the body skinned by Blender for one pose (see :func:`pose_basis`)."""
        apply_pose(self.arm, pose_basis(self.rest, rotations, heads, scales, width))
        return evaluated_vertices(self.body)

    def close(self) -> None:
        self.renderer.free()
        mesh, armature = self.body.data, self.arm.data
        bpy.data.objects.remove(self.body)
        bpy.data.objects.remove(self.arm)
        bpy.data.meshes.remove(mesh)
        bpy.data.armatures.remove(armature)
        bpy.data.scenes.remove(self.scene)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SilhouetteRenderer:
    """Offscreen silhouettes of a closed triangle mesh through OpenCV-convention cameras.

    All views of one call are drawn side by side into one framebuffer (a viewport per view) and read back once:
    1.5x faster than a draw and a read per view (measured), with the same pixels. Back faces are culled: Mesa's
    software rasteriser is bound by triangles, and every ray into a closed mesh enters through a front face, so the
    silhouette is the same (measured: no pixel differs over 3 clips x 75 frames x 32 views) in 2/3 of the time.
    """

    COLUMNS = 8

    def __init__(self, width: int, height: int):
        import gpu

        check_egl()
        _warm_up_gpu()
        self.width, self.height = width, height
        self.shader = gpu.shader.from_builtin("UNIFORM_COLOR")
        self._offscreens: dict = {}

    def _offscreen(self, rows: int):
        import gpu

        if rows not in self._offscreens:
            self._offscreens[rows] = gpu.types.GPUOffScreen(self.width * self.COLUMNS, self.height * rows)
        return self._offscreens[rows]

    def render(self, vertices: np.ndarray, triangles: np.ndarray, projections, cull: bool = True) -> np.ndarray:
        """(V, H, W) bool silhouettes; ``projections`` (V, 4, 4) are world-to-clip matrices (OpenGL clip space).
        ``cull``: draw front faces only (triangles wound counter-clockwise seen from outside), for closed meshes."""
        import gpu
        from gpu_extras.batch import batch_for_shader

        batch = batch_for_shader(self.shader, "TRIS", {"pos": vertices.astype(np.float32)}, indices=triangles)
        W, H, cols = self.width, self.height, self.COLUMNS
        out = np.empty((len(projections), H, W), dtype=bool)
        for first in range(0, len(projections), cols * 4):
            group = projections[first:first + cols * 4]
            rows = -(-len(group) // cols)
            offscreen = self._offscreen(rows)
            with offscreen.bind():
                fb = gpu.state.active_framebuffer_get()
                fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
                gpu.state.face_culling_set("BACK" if cull else "NONE")
                for k, proj in enumerate(group):
                    r, c = divmod(k, cols)
                    gpu.state.viewport_set(c * W, r * H, W, H)
                    with gpu.matrix.push_pop():
                        gpu.matrix.load_matrix(mathutils.Matrix.Identity(4))
                        gpu.matrix.load_projection_matrix(mathutils.Matrix(proj.tolist()))
                        self.shader.uniform_float("color", (1.0, 1.0, 1.0, 1.0))
                        batch.draw(self.shader)
                gpu.state.face_culling_set("NONE")  # the gpu state is global: leave it as Blender expects it
                buf = fb.read_color(0, 0, W * cols, H * rows, 1, 0, "UBYTE")
                buf.dimensions = W * cols * H * rows
                img = np.frombuffer(bytes(buf), dtype=np.uint8).reshape(H * rows, W * cols)
            tiles = img.reshape(rows, H, cols, W).transpose(0, 2, 1, 3).reshape(rows * cols, H, W)
            out[first:first + len(group)] = tiles[:len(group), ::-1] > 127  # OpenGL rows run bottom-up
        return out

    def free(self):
        for offscreen in self._offscreens.values():
            offscreen.free()
        self._offscreens.clear()


class SceneRenderer:
    """Depth-tested drawing of several vertex-coloured meshes into image crops of any size.

    Used for label images (one flat colour per player, the nearest surface
    wins) and for colour footage. Offscreen buffers are kept per size.
    """

    def __init__(self):
        import gpu

        check_egl()
        _warm_up_gpu()
        self.shader = gpu.shader.from_builtin("SMOOTH_COLOR")
        self._buffers: dict = {}

    def _buffer(self, width: int, height: int):
        import gpu

        key = (width, height)
        if key not in self._buffers:
            if len(self._buffers) > 16:
                self.free()
            self._buffers[key] = gpu.types.GPUOffScreen(width, height)
        return self._buffers[key]

    def render(self, meshes, projection: np.ndarray, width: int, height: int,
               background=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
        """(H, W, 4) uint8 RGBA; ``meshes`` are (vertices (V, 3), triangles (T, 3), colours (V, 4) in 0..1)."""
        import gpu
        from gpu_extras.batch import batch_for_shader

        width, height = int(width), int(height)  # gpu buffers refuse numpy integers as sizes
        offscreen = self._buffer(width, height)
        with offscreen.bind():
            fb = gpu.state.active_framebuffer_get()
            gpu.state.viewport_set(0, 0, width, height)
            fb.clear(color=background, depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            with gpu.matrix.push_pop():
                gpu.matrix.load_matrix(mathutils.Matrix.Identity(4))
                gpu.matrix.load_projection_matrix(mathutils.Matrix(projection.tolist()))
                for vertices, triangles, colours in meshes:
                    batch = batch_for_shader(self.shader, "TRIS", {"pos": np.asarray(vertices, np.float32),
                                                                   "color": np.asarray(colours, np.float32)}, indices=triangles)
                    batch.draw(self.shader)
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)
            buf = fb.read_color(0, 0, width, height, 4, 0, "UBYTE")
            buf.dimensions = width * height * 4
            img = np.frombuffer(bytes(buf), dtype=np.uint8).reshape(height, width, 4)
        return img[::-1].copy()  # OpenGL rows run bottom-up

    def free(self):
        for buf in self._buffers.values():
            buf.free()
        self._buffers.clear()


_warmed = False


def _warm_up_gpu() -> None:
    """In background mode the gpu module draws only after one Workbench render (measured)."""
    global _warmed
    if _warmed or not bpy.app.background:
        return
    import tempfile

    scene = bpy.data.scenes.new("spacetime_gpu_warmup")
    try:
        cam = bpy.data.objects.new("warmup_cam", bpy.data.cameras.new("warmup_cam"))
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 8
        with tempfile.TemporaryDirectory() as tmp:
            scene.render.filepath = os.path.join(tmp, "warmup.png")
            bpy.ops.render.render(write_still=True, scene=scene.name)
        bpy.data.objects.remove(cam)
    finally:
        bpy.data.scenes.remove(scene)
    _warmed = True


def opencv_to_gl_projection(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
                            near: float = 0.1, far: float = 1000.0) -> np.ndarray:
    """4x4 world-to-clip matrix drawing exactly what an OpenCV camera sees (pixel centres at integers); ``R``
    (..., 3, 3) and ``t`` (..., 3) may hold many cameras of one ``K``, giving (..., 4, 4)."""
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    # camera coords: x right, y down, z forward -> GL: x right, y up, z backward
    flip = np.array([1.0, -1.0, -1.0])
    view = np.zeros(R.shape[:-2] + (4, 4))
    view[..., :3, :3] = flip[:, None] * R
    view[..., :3, 3] = flip * t
    view[..., 3, 3] = 1.0
    W, H = width, height
    proj = np.zeros((4, 4))
    proj[0, 0] = 2 * fx / W
    proj[0, 1] = -2 * s / W
    proj[0, 2] = 1 - 2 * (cx + 0.5) / W
    proj[1, 1] = 2 * fy / H
    proj[1, 2] = 2 * (cy + 0.5) / H - 1
    proj[2, 2] = -(far + near) / (far - near)
    proj[2, 3] = -2 * far * near / (far - near)
    proj[3, 2] = -1
    return proj @ view
