"""The repository stands on its own: a user's clone has no development-set folder beside it (CI has one), so no
test may read it."""
import re

from conftest import ROOT

BESIDE = "sha" + "red"  # the folder beside CI's checkout; spelled in two parts so that this file does not match itself


def test_no_test_reads_the_folder_beside_the_checkout():
    pattern = re.compile(r"\.\./" + BESIDE + r"""|["']""" + BESIDE + r"""["']""")
    offenders = [f"{path.name}:{n}" for path in sorted((ROOT / "tests").glob("*.py"))
                 for n, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert not offenders, f"tests that read the folder beside the checkout: {offenders}"


def test_the_sample_capture_ships_with_its_truth_and_reference_scores():
    data = ROOT / "tests" / "data"
    for name in ("s02_walk_3cam/capture.json", "s02_walk_3cam/gt.json", "s02_walk_3cam/truth_cameras.json",
                 "s02_walk_3cam/masks/cam_left/000060.png", "s02_walk_3cam/footage/cam_right.mp4",
                 "reference_results/s02_walk_3cam.naive.json", "reference_results/s02_walk_3cam.scores.jsonl", "README.md"):
        assert (data / name).is_file(), name
