"""The repository stands on its own and ships what it says: a user's clone has no development-set folder beside it
(CI has one), so no test may read it; every data folder's terms are in the repository; the sample capture reads as
a capture; the version is one; and no clip of the subjects kept out of the project is in it."""
import ast
import json
import os
import re
import tomllib

from conftest import DATA, ROOT, SAMPLE
from addon.core.capture.format import Capture
from addon.core.results.joints import read_joints

BESIDE = "sha" + "red"  # the folder beside CI's checkout; spelled in two parts so that this file does not match itself
# CMU subjects whose motion must stay out of the project: no clip of theirs in a folder or in the default database
KEPT_OUT_SUBJECTS = {11, 131}
# a licence file's name: LICENSE, LICENSE.repo-MIT, USAGE_RIGHTS.txt, CMU-mocap-USAGE_RIGHTS.txt, COPYING...
LICENCE_NAME = re.compile(r"[\w.-]*(?:LICEN[CS]E|USAGE_RIGHTS|COPYING)[\w.-]*", re.IGNORECASE)
# a licence file named by its path in the repository: ../USAGE_RIGHTS.txt, ../../licenses/X.txt, real_lab_4cam/LICENSE
LICENCE_PATH = re.compile(r"(?<![\w./-])((?:\.\./|[\w-]+/)+" + LICENCE_NAME.pattern + ")", re.IGNORECASE)


def repository_files():
    """Every file of the checkout but version control's, the virtual environment and caches (hidden folders)."""
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d != "__pycache__"]
        for name in files:
            yield os.path.join(folder, name)


def test_no_test_reads_the_folder_beside_the_checkout():
    pattern = re.compile(r"\.\./" + BESIDE + r"""|["']""" + BESIDE + r"""["']""")
    offenders = [f"{path.name}:{n}" for path in sorted((ROOT / "tests").glob("*.py"))
                 for n, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert not offenders, f"tests that read the folder beside the checkout: {offenders}"


def test_every_licence_a_data_folder_names_is_there_and_agrees_with_its_copy_in_licenses():
    """Each folder with third-party data says where it came from (SOURCE.md or README.md) and names its terms by a
    path in the repository or keeps them beside the data; those files exist, are not empty, and every one outside
    licenses/ is the same text as a copy there, which the top-level README lists."""
    shipped = {p.name: p.read_bytes() for p in (ROOT / "licenses").iterdir()}
    assert shipped and all(len(text) > 200 for text in shipped.values()), sorted(shipped)
    readme = (ROOT / "README.md").read_text()
    assert all(f"licenses/{name}" in readme for name in shipped), "a licence in licenses/ that README.md does not name"
    notes = sorted({*ROOT.glob("data/**/SOURCE.md"), *DATA.glob("**/SOURCE.md"), DATA / "README.md", ROOT / "README.md"})
    assert len(notes) >= 7, notes  # three mocap folders, the body, the lab recording and the two READMEs
    for note in notes:
        named = [(note.parent / path.rstrip(".")).resolve() for path in LICENCE_PATH.findall(note.read_text())]
        beside = [p for p in note.parent.iterdir() if p.is_file() and LICENCE_NAME.fullmatch(p.name)]
        assert named or beside, f"{note.relative_to(ROOT)} names no licence file and has none beside it"
        for path in named + beside:
            assert path.is_file() and path.stat().st_size > 200, f"{note.relative_to(ROOT)}: {path} is missing or empty"
            if path.parent != ROOT / "licenses" and path != ROOT / "LICENSE":  # LICENSE: the add-on's own
                assert path.read_bytes() in shipped.values(), f"{path.relative_to(ROOT)} differs from every copy in licenses/"


def test_the_sample_capture_reads_as_a_capture_with_its_truth_and_reference_scores():
    capture = Capture.open(SAMPLE)
    assert capture.validate(deep=True) == {1: len(capture.frames) * len(capture.cameras)}  # every mask, player 1 in each
    assert all(capture.footage_kind(name) == "video" for name in capture.camera_names)
    gt = read_joints(SAMPLE / "gt.json")
    assert list(gt.players) == ["1"] and gt.players["1"].frames.tolist() == list(capture.frames)
    assert gt.players["1"].positions.shape == (len(capture.frames), 15, 3)
    truth_cameras = json.loads((SAMPLE / "truth_cameras.json").read_text())["cameras"]
    assert [c["name"] for c in truth_cameras] == capture.camera_names
    naive = read_joints(DATA / "reference_results" / "s02_walk_3cam.naive.json")
    assert naive.players["1"].frames.tolist() == list(capture.frames)
    rows = [json.loads(line) for line in (DATA / "reference_results" / "s02_walk_3cam.scores.jsonl").read_text().splitlines()]
    assert {row["result"] for row in rows} == {"s02_walk_3cam/gt.json", "reference_results/s02_walk_3cam.naive.json"}


def test_the_manifest_and_the_package_give_one_version():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    tree = ast.parse((ROOT / "addon" / "__init__.py").read_text())
    versions = {node.targets[0].id: ast.literal_eval(node.value) for node in tree.body
                if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name)
                and node.targets[0].id in ("__version__", "bl_info")}
    assert "__version__" in versions or "bl_info" in versions, "addon/__init__.py states no version"
    if "__version__" in versions:
        assert versions["__version__"] == manifest["version"], (versions, manifest["version"])
    if "bl_info" in versions:
        assert ".".join(map(str, versions["bl_info"]["version"])) == manifest["version"], (versions, manifest["version"])


def test_no_clip_of_a_kept_out_subject_is_in_the_repository_or_the_default_database():
    from addon.core.database.build_plan import DEFAULT_CLIPS

    def subject(name):  # CMU names a trial <subject>_<trial>: 11_01.bvh, 131_04.amc
        match = re.match(r"0*(\d+)_\d+\b", os.path.basename(name))
        return int(match.group(1)) if match else None

    found = [path for path in repository_files() if subject(path) in KEPT_OUT_SUBJECTS]
    assert not found, found
    assert DEFAULT_CLIPS and not [c for c in DEFAULT_CLIPS if subject(c) in KEPT_OUT_SUBJECTS]
    # the test can tell: the names it reads are CMU trials
    assert subject("data/mocap/cmu_mb/131_04.bvh") == 131 and subject(DEFAULT_CLIPS[0]) is not None


def test_the_demo_database_holds_none_of_the_motion_the_demo_scores():
    import fnmatch

    from addon.demo import DEMO_CLIPS, DEMO_HELD_OUT, demo_clips

    stems = [os.path.basename(c)[:-4] for c in demo_clips()]
    assert sorted(stems) == sorted(DEMO_CLIPS)  # every listed clip is shipped
    assert not [s for s in stems if any(fnmatch.fnmatch(s, pat) for pat in DEMO_HELD_OUT)]
    assert "02_01" not in stems and "07_04" not in stems  # the demo capture's two players' clips
