"""EstimateSettings is the one place of every parameter: the command line and the Blender panel take their defaults
and ranges from it and agree, validate() is the range check, a weight set goes through the panel whole, and the
stepping pipeline reports its progress and keeps the players it finished when it is stopped."""
import json
from dataclasses import fields, replace

import numpy as np
import pytest

from addon.core.errors import SpacetimeError
from addon.core.estimate.settings import EstimateSettings, spec_of, specs


def _cli_settings(*options):
    """The EstimateSettings `estimate CAPTURE --out R ...options` runs with (the command's own parsing)."""
    from addon.cli import ESTIMATE_OPTIONS, build_parser, settings_from

    args = build_parser().parse_args(["estimate", "capture", "--out", "r.json", *map(str, options)])
    return settings_from(args, ESTIMATE_OPTIONS, EstimateSettings())


def _accepted_by_cli(name, value) -> bool:
    from addon.cli import option_of

    try:
        return getattr(_cli_settings(option_of(name), value), name) == value
    except (SpacetimeError, SystemExit):  # refused by the range check, or by argparse's choices
        return False


def test_the_command_line_and_the_panel_take_defaults_and_ranges_from_estimate_settings_and_agree(blender):
    from addon.cli import ESTIMATE_OPTIONS, TUNE_OPTIONS

    defaults = EstimateSettings()
    assert _cli_settings() == defaults  # no option given: every field at EstimateSettings' default
    props = blender.context.scene.spacetime
    rna = props.bl_rna.properties
    on_panel = [f.name for f, spec in specs() if spec.panel]
    assert {"window", "hypotheses", "iterations", "evidence", "c_flow", "w_s"} <= set(on_panel)
    for name in on_panel:
        spec, prop = spec_of(name), rna[name]
        if spec.kind == "choice":
            assert [item.identifier for item in prop.enum_items] == list(spec.choices) and prop.default == defaults.evidence
            continue
        assert prop.default == pytest.approx(getattr(defaults, name), rel=1e-7), name  # floats: single precision
        assert (prop.hard_min, prop.hard_max) == pytest.approx((spec.low, spec.high)), name
        assert getattr(props, name) == pytest.approx(getattr(defaults, name), rel=1e-7), name
    # where both take a parameter, they take the same values: the range's ends, nothing beyond them
    for name in set(on_panel) & set(ESTIMATE_OPTIONS + TUNE_OPTIONS):
        spec = spec_of(name)
        if spec.kind == "choice":
            assert all(_accepted_by_cli(name, c) for c in spec.choices) and not _accepted_by_cli(name, "other")
            continue
        low, high = int(spec.low), int(spec.high)
        assert _accepted_by_cli(name, low) and _accepted_by_cli(name, high), name
        assert not _accepted_by_cli(name, low - 1) and not _accepted_by_cli(name, high + 1), name
        setattr(props, name, high + 1)
        assert getattr(props, name) == high, name  # the panel cannot go past the end either
        setattr(props, name, low)
    # the window: odd numbers from 1 to 31 in both (the panel used to stop at 15 and take even windows)
    assert [w for w in range(0, 34) if _accepted_by_cli("window", w)] == list(range(1, 32, 2))
    for even in (2, 16, 30):
        props.window = even
        assert props.window % 2 == 1 and abs(props.window - even) == 1
    assert rna["iterations"].hard_max == 200 and _accepted_by_cli("iterations", 200)  # one cap (was 200 and 100)


def test_one_player_id_bound_everywhere(blender, sample_copy):
    from addon.cli import parse_players
    from addon.core.capture.format import MAX_PLAYER_ID, UNKNOWN_LABEL, Capture
    from addon.core.errors import CaptureError

    assert MAX_PLAYER_ID == UNKNOWN_LABEL - 1 == 65534
    from addon.blender.properties import SpacetimePlayer

    assert SpacetimePlayer.bl_rna.properties["player_id"].hard_max == MAX_PLAYER_ID
    assert blender.ops.spacetime.relabel_player.get_rna_type().properties["target"].hard_max == MAX_PLAYER_ID
    assert parse_players(str(MAX_PLAYER_ID)) == [MAX_PLAYER_ID]
    with pytest.raises(SpacetimeError, match=str(MAX_PLAYER_ID)):
        parse_players(str(MAX_PLAYER_ID + 1))
    with pytest.raises(SpacetimeError, match=str(MAX_PLAYER_ID)):
        EstimateSettings(players=(MAX_PLAYER_ID + 1,)).validate()
    meta = json.loads((sample_copy / "capture.json").read_text())
    meta["players"] = [{"id": MAX_PLAYER_ID + 1, "name": "unknown"}]
    (sample_copy / "capture.json").write_text(json.dumps(meta))
    with pytest.raises(CaptureError, match=str(MAX_PLAYER_ID)):
        Capture.open(sample_copy)


def test_validate_rejects_every_value_out_of_its_range_in_one_line_naming_the_field():
    assert EstimateSettings().validate() == EstimateSettings() and EstimateSettings.paper().validate()
    checked = 0
    for f, spec in specs():
        if spec.kind in ("int", "float"):
            bad = [spec.low - 1, spec.high + 1, float("nan"), True, "5"] + ([2] if spec.odd else [])
            good = [spec.low, spec.high] if not spec.odd else [spec.low, spec.high, 3]
        elif spec.kind == "choice":
            bad, good = ["nonsense", None], list(spec.choices)
        elif spec.kind == "bool":
            bad, good = [1, "yes"], [True, False]
        elif spec.kind == "ints":
            bad, good = [(0,), (spec.high + 1,), (), ("1",)], [(1,), (int(spec.high),), None]
        else:
            bad, good = [(), ("initial", "nonsense")], [("initial",), ("initial", "optimise")]
        for value in good:
            if spec.kind == "int" or spec.kind == "ints" and value is not None:
                value = type(value)(int(v) for v in value) if isinstance(value, tuple) else int(value)
            assert replace(EstimateSettings(), **{f.name: value}).validate() is not None
        for value in bad:
            with pytest.raises(SpacetimeError) as caught:
                replace(EstimateSettings(), **{f.name: value}).validate(name_of=lambda n: f"--{n}")
            message = str(caught.value)
            assert message.startswith(f"--{f.name} must be {spec.describe()}, not ") and "\n" not in message, message
            checked += 1
    assert checked > 100
    with pytest.raises(SpacetimeError, match="window must be an odd number of frames from 1 to 31, not 4"):
        EstimateSettings(window=4).validate()


def test_the_stage_inputs_defaults_are_written_once_and_the_paper_once():
    from addon.core.estimate.consistency import ConsistencyWeights
    from addon.core.estimate.initial import InitialSettings
    from addon.core.estimate.optimise import OptimiseSettings
    from addon.core.estimate.tuning import default_weights, load_weights, paper_weights

    settings = EstimateSettings()
    for stage, cls in (("initial", InitialSettings), ("consistency", ConsistencyWeights), ("optimise", OptimiseSettings)):
        # every parameter of a stage's input is a field of EstimateSettings, whose default is the input's own
        assert sorted(settings.stage_input(stage)) == sorted(f.name for f in fields(cls)), stage
    assert settings.initial_settings() == InitialSettings() and settings.consistency_weights() == ConsistencyWeights()
    assert settings.optimise_settings() == OptimiseSettings()
    paper = EstimateSettings.paper()
    table_1 = {"w_s": 9.0, "w_f": 15.0, "w_db": 0.05, "w_rot": 0.1, "w_p": 1.0, "w_l": 1.0}  # the paper's Table I
    assert paper.weights("optimise") == table_1 == paper_weights().optimise == load_weights("paper").optimise
    assert (paper.filling_points, paper.temporal) == ("joints+midpoints", "velocity")  # the terms as printed
    assert paper.window == settings.window and paper.iterations == settings.iterations  # Table I says nothing of them
    assert default_weights().settings() == settings and paper_weights().settings(paper) == paper


def test_a_weight_sets_flow_weight_survives_a_load_into_the_panel(blender, tmp_path):
    from addon.blender.properties import panel_settings
    from addon.core.estimate.tuning import default_weights, load_weights, save_weights

    tuned = default_weights()
    tuned.consistency["flow"] = 0.25
    tuned.optimise["w_db"] = 0.07
    save_weights(tmp_path / "tuned.json", tuned)
    ops, props = blender.ops.spacetime, blender.context.scene.spacetime
    assert ops.load_weights(filepath=str(tmp_path / "tuned.json")) == {"FINISHED"}
    assert props.c_flow == pytest.approx(0.25) and props.w_db == pytest.approx(0.07, rel=1e-6)
    # read back exactly as written (the panel keeps single precision floats), and written out again whole
    assert panel_settings(props).c_flow == 0.25 and panel_settings(props).w_db == 0.07
    assert ops.save_weights(filepath=str(tmp_path / "again.json")) == {"FINISHED"}
    again = load_weights(tmp_path / "again.json")
    assert again.consistency == tuned.consistency and again.optimise == tuned.optimise


@pytest.fixture(scope="module")
def two_player_capture(tmp_path_factory):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    players = [PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh"), PlayerSpec(2, "data/mocap/cmu_mb/02_01.bvh", start_xy=(-11.0, -13.0))]
    return generate_capture(CaptureSpec(players, n_frames=8, n_cameras=2, seed=5, footage=None),
                            tmp_path_factory.mktemp("steps") / "capture")


def test_the_stepping_pipeline_reports_every_unit_and_keeps_the_players_finished_when_stopped(two_player_capture,
                                                                                               walks_db):
    from addon.core.capture.format import Capture
    from addon.core.estimate.pipeline import estimate, estimate_steps

    capture = Capture.open(two_player_capture)
    settings = EstimateSettings(iterations=2)
    heard = []
    fitted = estimate(capture, walks_db, settings, progress=lambda *p: heard.append(p))
    done = [d for d, _t, _n in heard]
    total = 1 + 2 * (1 + 1 + 2)  # the masks; per player: initial, consistency, 2 iterations
    assert {t for _d, t, _n in heard} == {total} and done == sorted(done) and done[-1] == total
    assert any("optimisation iteration 1 of 2" in n for _d, _t, n in heard) and sorted(fitted) == ["1", "2"]
    # the same steps, stopped after player 1's last one (a cancelled operator): player 1 is kept, whole
    kept = {}
    steps = estimate_steps(capture, walks_db, settings, results=kept)
    for done_now, _total, note in steps:
        if note.startswith("player 1 ") and done_now == 1 + 4:
            break
    steps.close()
    assert sorted(kept) == ["1"] and sorted(kept["1"]) == ["consistency", "initial", "optimise"]
    np.testing.assert_array_equal(kept["1"]["optimise"].positions, fitted["1"]["optimise"].positions)
