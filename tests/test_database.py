"""The pose database builder: BVH reading, retargeting, Blender skinning and silhouettes, the database file."""
import json
import shutil

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from conftest import ROOT
from addon.core.database.bvh import load_clip, parse_bvh
from addon.core.database.format import PoseDatabase
from addon.core.errors import DatabaseError
from addon.core.results.joints import read_joints
from addon.core.database.silhouette import PACKED_BYTES, unpack
from addon.core.skeleton import BVH_TO_WORLD, CMU_SKELETON, CMU_UNIT_METRES, FIT_JOINTS, FIT_SKELETON, cmu_to_fit

CLIPS = [ROOT / "data" / "mocap" / "cmu_mb" / "09_03.bvh", ROOT / "data" / "mocap" / "cmu_daz" / "10_03.bvh"]


@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import BuildConfig

    out = tmp_path_factory.mktemp("db") / "small.stpdb"
    config = BuildConfig(clips=[str(c) for c in CLIPS], azimuths=8, elevations=(20.0,), prune_mm=0.0)  # every frame
    db = build_database(config, out)
    # keep the contact sheet as an artefact of the test run, to look at
    artefacts = ROOT / ".cache" / "test-artifacts"
    artefacts.mkdir(parents=True, exist_ok=True)
    shutil.copy2(out / "contact_sheet.png", artefacts / "database_contact_sheet.png")
    return db, config


def test_bvh_reader_agrees_with_blenders_importer(tmp_path):
    import bpy

    path = CLIPS[0]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path), global_scale=CMU_UNIT_METRES, frame_start=1, use_fps_scale=False,
                            rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y")
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bvh = parse_bvh(path)
    ours = bvh.global_positions() @ BVH_TO_WORLD.T * CMU_UNIT_METRES
    names = [n for n in bvh.joints if n in arm.pose.bones]
    worst = 0.0
    for frame in (1, 17, 60, bvh.n_frames):
        bpy.context.scene.frame_set(frame)
        theirs = np.array([np.array(arm.matrix_world @ arm.pose.bones[n].head) for n in names])
        worst = max(worst, np.abs(theirs - ours[frame - 1, [bvh.index(n) for n in names]]).max())
    assert len(names) == 31 and worst < 1e-4


def test_clip_reproduces_the_independent_generators_truth(sample_path):
    """Resampling, units, axes and the restored thorax agree with the sample's gt to a fraction of a millimetre."""
    from scipy.spatial.transform import Rotation

    clip = load_clip(ROOT / "data" / "mocap" / "cmu_mb" / "02_01.bvh", 25.0, start_time=0.25)
    fit = cmu_to_fit(clip.positions)[:60]
    gt = read_joints(sample_path / "gt.json").players["1"].positions
    # the sample's README: world = Rz(70.3190 deg) (p - o) + (-14.2306, -15.0130, 0)
    origin = np.array([fit[:, 0, 0].mean(), fit[:, 0, 1].mean(), 0.01296])
    world = (fit - origin) @ Rotation.from_euler("z", 70.3190, degrees=True).as_matrix().T + [-14.2306, -15.0130, 0.0]
    assert np.abs(world - gt).max() < 1e-4


def test_daz_clips_read_through_the_name_map():
    clip = load_clip(CLIPS[1], 25.0)
    assert clip.has_joint[CMU_SKELETON.index("LeftUpLeg")] and not clip.has_joint[CMU_SKELETON.index("LeftToeBase")]
    fit = cmu_to_fit(clip.positions)
    height = fit[:, FIT_JOINTS.index("head"), 2] - fit[:, [FIT_JOINTS.index("l_ankle"), FIT_JOINTS.index("r_ankle")], 2].min(1)
    assert 1.2 < np.median(height) < 1.9  # centimetres converted: an adult standing height (head base to ankle)


def test_blender_skinning_equals_core_skinning():
    import bpy

    from addon.core.database.template import load_template, pose_template, rest_alignment, skin
    from addon.blender.engine import apply_pose, build_template_objects, evaluated_vertices, pose_basis, rest_matrices

    bpy.ops.wm.read_factory_settings(use_empty=True)
    template = load_template()
    arm, body = build_template_objects(template)
    clip = load_clip(CLIPS[0], 25.0)
    delta, positions = pose_template(template, clip.global_rotations, clip.positions[:, 0], rest_alignment(template, clip.rest_offsets))
    rest = rest_matrices(arm)
    for f in (0, 7):
        apply_pose(arm, pose_basis(rest, delta[f], positions[f]))
        blender = evaluated_vertices(body)
        assert np.abs(blender - skin(template, delta[f:f + 1], positions[f:f + 1])[0]).max() < 1e-4
        heads = np.array([np.array(arm.pose.bones[n].head) for n in CMU_SKELETON.joints])
        assert np.abs(heads - positions[f]).max() < 1e-5


def test_entries_2d_joints_land_inside_their_silhouettes(small_db):
    db, _ = small_db
    assert db.n_entries == db.n_poses * 8 and db.n_views == 8
    grids = unpack(np.asarray(db.bits))
    inside = []
    for e in range(0, db.n_entries, 7):
        grid = binary_dilation(grids[e], iterations=1)
        j = np.round(db.joints2d[e] - 0.5).astype(int)  # cell (r, c) spans [c, c + 1)
        ok = (j[:, 0] >= 0) & (j[:, 0] < 32) & (j[:, 1] >= 0) & (j[:, 1] < 40)
        inside.append(np.where(ok, grid[np.clip(j[:, 1], 0, 39), np.clip(j[:, 0], 0, 31)], False))
    assert np.mean(inside) > 0.95
    assert (db.path / "contact_sheet.png").is_file()


def test_rerendering_an_entry_reproduces_its_bits(small_db):
    from addon.blender.database_build import render_clip, start_engine

    db, config = small_db
    engine = start_engine(config)
    try:
        again = render_clip(engine, config, CLIPS[0])
    finally:
        engine.close()
    first = db.clip_first_pose[0]  # segment 0: the first clip's own motion, every frame (nothing pruned)
    n = db.clip_n_poses[0]
    assert db.segment_source[0] == 0 and not db.segment_mirrored[0] and n == len(again["bits"])
    stored = np.asarray(db.bits[first * 8:(first + n) * 8])
    assert np.array_equal(again["bits"].reshape(-1, PACKED_BYTES), stored)
    # the mirrored motion's entries are the same renders flipped left to right, from the mirrored views
    mirror = int(np.flatnonzero(np.asarray(db.segment_mirrored) & (np.asarray(db.segment_source) == 0))[0])
    m_first = db.clip_first_pose[mirror]
    assert np.array_equal(again["mirror_bits"].reshape(-1, PACKED_BYTES), np.asarray(db.bits[m_first * 8:(m_first + n) * 8]))


def test_the_fast_render_path_gives_the_reference_entries():
    """The build's shortcuts change no entry: back faces culled against every face drawn, the views' cameras moved
    with the pelvis against one camera per view, the grid fit of all views at once against one view at a time."""
    from addon.blender.database_build import Engines
    from addon.blender.engine import opencv_to_gl_projection
    from addon.core.database.build_plan import BuildConfig, ViewRig, load_motion, view_camera
    from addon.core.database.chunks import pose_entries
    from addon.core.database.silhouette import fit_to_grid, pack

    config = BuildConfig(clips=[], azimuths=8)
    rig = ViewRig(config)
    engines = Engines(config)
    try:
        engine = engines.get("heavy")
        motion = load_motion(config, CLIPS[1], "heavy", engines.template)  # a kick: legs far from the body
        on_cells = 0
        for f in np.linspace(0, len(motion.fit) - 1, 6).astype(int):
            pelvis = motion.fit[f, 0]
            cams = [view_camera(config, az, el, pelvis) for az, el in config.views()]
            assert np.allclose(rig.translations(pelvis), [c.t for c in cams], atol=1e-9)
            assert np.allclose(rig.project(motion.fit[f], pelvis), [c.project(motion.fit[f]) for c in cams], atol=1e-6)
            vertices = engine.posed_vertices(motion.rotations[f], motion.heads[f], motion.scales[f], 1.07)
            projections = opencv_to_gl_projection(rig.K, rig.R, rig.translations(pelvis), rig.width, rig.height)
            assert np.allclose(projections, [opencv_to_gl_projection(c.K, c.R, c.t, c.width, c.height) for c in cams])
            culled = engine.renderer.render(vertices, engine.body_template.triangles, projections)
            every_face = engine.renderer.render(vertices, engine.body_template.triangles, projections, cull=False)
            assert culled.any(axis=(1, 2)).all() and np.array_equal(culled, every_face)
            masks = np.concatenate([culled, np.zeros_like(culled[:1]), culled[:1, ::-1]])  # an empty view, a flip
            uv = rig.project(motion.fit[f], pelvis)
            uv = np.concatenate([uv, uv[:1], uv[:1]])
            for flip in (False, True):
                bits, joints2d = pose_entries(masks, uv, rig.width, flip)
                for v, mask in enumerate(masks):
                    fitted = fit_to_grid(mask[:, ::-1] if flip else mask)
                    if fitted is None:
                        assert not bits[v].any() and np.isnan(joints2d[v]).all()
                        continue
                    grid, _occluded, gfit = fitted
                    on_cells += int(grid.sum())
                    assert np.array_equal(bits[v], pack(grid))
                    mine = uv[v][FIT_SKELETON.mirror] if flip else uv[v]
                    if flip:
                        mine = np.stack([rig.width - 1 - mine[:, 0], mine[:, 1]], axis=1)
                    assert np.allclose(joints2d[v], gfit.image_to_grid(mine), atol=1e-4)
        assert on_cells > 6 * 2 * 9 * 150  # real bodies, not empty grids
    finally:
        engines.close()


def test_a_held_out_copy_drops_the_subject_and_the_clips_on_its_proportions(small_db, tmp_path):
    from addon.core.database.assemble import hold_out

    db, _ = small_db
    assert db.header["donors"] == {"10_03": "09"}  # the Daz kick was given subject 9's proportions
    source = np.asarray(db.segment_source)
    copy = hold_out(db.path, ["10_*"], tmp_path / "no10.stpdb", log=lambda _line: None)
    kept = np.flatnonzero(source == 0)
    first, n = np.asarray(db.clip_first_pose)[kept], np.asarray(db.clip_n_poses)[kept]
    entries = np.concatenate([np.arange(f * 8, (f + k) * 8) for f, k in zip(first, n)])
    assert copy.n_entries == len(entries) < db.n_entries
    assert np.array_equal(np.asarray(copy.bits), np.asarray(db.bits)[entries])
    assert copy.header["held_out"]["clips"] == ["10_03"] and copy.header["config_hash"] != db.header["config_hash"]
    with pytest.raises(DatabaseError, match="no poses"):  # subject 9 out takes the kick on its proportions too
        hold_out(db.path, ["09_*"], tmp_path / "no09.stpdb")
    with pytest.raises(DatabaseError, match="no clip matching"):
        hold_out(db.path, ["77_*"], tmp_path / "no77.stpdb")
    with pytest.raises(DatabaseError, match="another folder"):
        hold_out(db.path, ["10_*"], db.path)


def test_temporal_neighbour_lookup(small_db):
    db, _ = small_db
    clip1_first = int(db.clip_first_pose[1])
    entry = db.entry(clip1_first + 3, 5)
    later = db.neighbour(entry, 2)
    assert db.pose_of(later) == clip1_first + 5 and db.view_of(later) == 5
    assert db.clip_of_pose[db.pose_of(later)] == 1
    assert db.neighbour(entry, -4) == -1  # before the clip's first frame: absent, not the previous clip
    last = db.entry(clip1_first + db.clip_n_poses[1] - 1, 0)
    assert db.neighbour(last, 1) == -1
    many = db.neighbour(np.arange(db.n_entries), 1)
    assert (many == -1).sum() == len(db.clip_n_poses) * db.n_views


def test_database_stores_angle_space_poses(small_db):
    from addon.core.skeleton import FIT_SKELETON

    db, _ = small_db
    positions = FIT_SKELETON.forward(db.angle_poses())
    assert np.abs(positions - np.asarray(db.fit_positions)).max() < 1e-4


def test_up_to_date_database_is_left_alone(small_db):
    from addon.blender.database_build import build_database

    db, config = small_db
    stamp = (db.path / "bits.npy").stat().st_mtime_ns
    log = []
    build_database(config, db.path, log=log.append)
    assert "up to date" in log[0] and (db.path / "bits.npy").stat().st_mtime_ns == stamp


def test_corrupt_or_old_databases_are_refused(small_db, tmp_path):
    db, _ = small_db
    copy = tmp_path / "copy.stpdb"
    shutil.copytree(db.path, copy)
    assert PoseDatabase.load(copy).n_entries == db.n_entries
    data = bytearray((copy / "bits.npy").read_bytes())
    data[-5] ^= 0xFF
    (copy / "bits.npy").write_bytes(bytes(data))
    with pytest.raises(DatabaseError, match="bits.npy does not match its checksum"):
        PoseDatabase.load(copy)
    header = json.loads((db.path / "header.json").read_text())
    header["version"] = 0
    shutil.rmtree(copy)
    shutil.copytree(db.path, copy)
    (copy / "header.json").write_text(json.dumps(header))
    with pytest.raises(DatabaseError, match="version 0, this add-on reads version 1"):
        PoseDatabase.load(copy)
    with pytest.raises(DatabaseError, match="not a pose database"):
        PoseDatabase.load(tmp_path)


def test_building_leaves_the_users_scene_alone(tmp_path):
    import bpy

    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import BuildConfig

    bpy.ops.wm.read_factory_settings(use_empty=True)
    user_obj = bpy.data.objects.new("users_empty", None)
    bpy.context.scene.collection.objects.link(user_obj)
    scenes_before = [s.name for s in bpy.data.scenes]
    config = BuildConfig(clips=[str(CLIPS[0])], azimuths=2, elevations=(15.0,))
    db = build_database(config, tmp_path / "tiny.stpdb")
    assert db.n_views == 2
    assert [s.name for s in bpy.data.scenes] == scenes_before
    assert [o.name for o in bpy.context.scene.objects] == ["users_empty"]
    assert not bpy.data.armatures and not bpy.data.meshes


def test_fitted_poses_are_added_as_new_clips(small_db, tmp_path, sample_path):
    """"Add poses to database": a result's players become clips, rendered with the database's own views."""
    from addon.blender.database_build import append_result
    from addon.core.database.template import load_template, pose_from_fit

    db, _ = small_db
    copy = tmp_path / "grown.stpdb"
    shutil.copytree(db.path, copy)
    log = []
    grown = append_result(copy, sample_path / "gt.json", log=log.append)
    assert grown.n_poses == db.n_poses + 60 and len(grown.clip_n_poses) == len(db.clip_n_poses) + 1
    assert grown.header["config_hash"] == db.header["config_hash"]  # a rebuild from the same clips keeps them
    assert grown.header["appended"][0]["name"] == "gt:player1:1-60" and "added 60 poses" in log[0]
    # the old entries are untouched, the new clip has temporal neighbours
    assert np.array_equal(np.asarray(grown.bits[:db.n_entries]), np.asarray(db.bits))
    first_new = db.n_poses
    e = grown.entry(first_new + 10, 3)
    assert grown.pose_of(grown.neighbour(e, 5)) == first_new + 15 and grown.neighbour(grown.entry(first_new, 0), -1) == -1
    # the template follows the fitted limbs exactly
    gt = read_joints(sample_path / "gt.json").players["1"].positions
    _, positions = pose_from_fit(load_template(), gt)
    fit = cmu_to_fit(positions)
    for a, b in (("l_shoulder", "l_elbow"), ("r_knee", "r_ankle")):
        i, j = FIT_JOINTS.index(a), FIT_JOINTS.index(b)
        u, v = gt[:, j] - gt[:, i], fit[:, j] - fit[:, i]
        cos = (u * v).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
        assert cos.min() > 0.9999
    new_grids = unpack(np.asarray(grown.bits[db.n_entries:]))
    assert new_grids.sum(axis=(1, 2)).min() > 100  # every new entry has a silhouette


def test_operators_build_a_database_and_add_poses(blender, tmp_path, sample_path):
    """The Database section's operators in headless Blender: build from chosen BVH files, then grow it."""
    scene = blender.context.scene
    scene.spacetime.database_path = str(tmp_path / "ui.stpdb")
    clip = CLIPS[0]
    result = blender.ops.spacetime.build_database(directory=str(clip.parent), files=[{"name": clip.name}])
    assert result == {"FINISHED"}
    db = PoseDatabase.load(tmp_path / "ui.stpdb")
    assert db.header["clips"] == ["09_03"] and db.n_views == 32
    from addon.blender.database_ops import database_summary

    assert database_summary(db.path).startswith(f"{db.n_entries} entries")
    assert blender.ops.spacetime.add_poses_to_database(filepath=str(sample_path / "gt.json")) == {"FINISHED"}
    assert PoseDatabase.load(tmp_path / "ui.stpdb").n_poses == db.n_poses + 60
    with pytest.raises(RuntimeError, match="has no player 9"):
        blender.ops.spacetime.add_poses_to_database(filepath=str(sample_path / "gt.json"), players="9")


def test_an_interrupted_build_continues_from_its_finished_clips(tmp_path):
    from addon.blender.database_build import build_database, build_steps
    from addon.core.database.build_plan import BuildConfig
    from addon.core.database.bvh import resampled_frame_count

    config = BuildConfig(clips=[str(c) for c in CLIPS], azimuths=2, elevations=(15.0,), prune_mm=0.0)
    first_clip = resampled_frame_count(CLIPS[0], 25.0)
    seen = []
    steps = build_steps(config, tmp_path / "r.stpdb", progress=lambda done, total: seen.append(done))
    while not seen or seen[-1] < first_clip + 3:
        next(steps)
    steps.close()  # what Esc in the operator and Ctrl-C on the command line do
    work = tmp_path / "r.stpdb.work"
    assert len(list(work.glob("*.npz"))) == 1 and not (tmp_path / "r.stpdb").exists()
    resumed = []
    db = build_database(config, tmp_path / "r.stpdb", progress=lambda done, total: resumed.append(done))
    assert resumed[0] == first_clip  # the finished clip counts at once, without rendering
    # two clips, each with its mirrored motion: four segments of temporal neighbours
    assert sorted(np.asarray(db.segment_source).tolist()) == [0, 0, 1, 1] and not work.exists()


def test_a_second_build_of_the_same_database_is_refused_while_one_runs(tmp_path):
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import BuildConfig
    from addon.core.database.chunks import lock_work_folder

    out = tmp_path / "busy.stpdb"
    work = tmp_path / "busy.stpdb.work"
    work.mkdir()
    held = lock_work_folder(work, out)  # as a running build holds it
    try:
        with pytest.raises(DatabaseError, match="another build of .* is running"):
            build_database(BuildConfig(clips=[str(CLIPS[0])], azimuths=2, elevations=(15.0,)), out)
    finally:
        held.close()
