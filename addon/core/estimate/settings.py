"""Every parameter of the estimate in one place: its default, its range, its help and the paper's value.

:class:`EstimateSettings` is what the pipeline, ``resume``, ``tune`` and the chunked run take. The command line's
options (``addon.cli``) and the Blender panel's properties (``addon.blender.properties``) are generated from its
fields' metadata (:class:`Spec`), and :meth:`EstimateSettings.validate` is the one range check.

The stages keep their own inputs (:class:`~.initial.InitialSettings`, :class:`~.consistency.ConsistencyWeights`,
:class:`~.optimise.OptimiseSettings`), where each default is written beside the reason for it; the fields here
read those defaults and :meth:`EstimateSettings.initial_settings` and its siblings build the inputs back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Callable

from ..capture.format import MAX_PLAYER_ID
from ..errors import SpacetimeError
from .consistency import SCALE_DB, SCALE_T, ConsistencyWeights
from .initial import LABELLING_SETS, InitialSettings
from .optimise import MAX_BODY_WIDTH, OptimiseSettings

STAGES = ("initial", "consistency", "optimise")
WEIGHT_LIMIT = 1e6  # larger than any weight that means something: a bigger one is a typo
_INPUTS = {"initial": InitialSettings(), "consistency": ConsistencyWeights(), "optimise": OptimiseSettings()}
_NO_VALUE = object()


@dataclass(frozen=True)
class Spec:
    """What a field of EstimateSettings means and takes."""

    help: str
    kind: str  # "int", "float", "bool", "choice", or a comma-separated list: "ints", "choices"
    stage: str | None = None  # the stage it belongs to ("initial", "consistency", "optimise"); None: the pipeline's
    into: str | None = None  # its name in that stage's input; None: not part of the stage's input
    low: float | None = None
    high: float | None = None
    odd: bool = False
    choices: tuple = ()
    noun: str = ""  # what the values are, for messages ("frames", "player ids")
    optional: bool = False  # None is valid too (and means "all", as for the players)
    paper: object = _NO_VALUE  # the paper's value (Table I for the weights)
    cli: bool = False  # an option of the command line
    panel: str | None = None  # its label on the Estimate panel; None: not on the panel
    weight: bool = False  # one of the weights of eq. 2 or eq. 4 (a weight set, ``tune``)

    @property
    def has_paper(self) -> bool:
        return self.paper is not _NO_VALUE

    def describe(self) -> str:
        """What a valid value is, e.g. "an odd number of frames from 1 to 31"."""
        span = f" from {_number(self.low)} to {_number(self.high)}" if self.low is not None else ""
        of = f" of {self.noun}" if self.noun else ""
        if self.kind == "int":
            return f"{'an odd number' if self.odd else 'a whole number'}{of}{span}"
        if self.kind == "float":
            return f"a number{of}{span}"
        if self.kind == "bool":
            return "true or false"
        if self.kind == "choice":
            return f"one of {', '.join(self.choices)}"
        if self.kind == "ints":
            return f"comma-separated {self.noun or 'whole numbers'}{span}"
        return f"comma-separated {self.noun or 'names'} among {', '.join(self.choices)}"

    def problem(self, value) -> str | None:
        """None if ``value`` is valid, else what it must be and what it is."""
        if value is None and self.optional or self._valid(value):
            return None
        return f"must be {self.describe()}, not {_shown(value)}"

    def _valid(self, value) -> bool:
        if self.kind in ("ints", "choices"):
            return isinstance(value, tuple) and len(value) > 0 and all(self._valid_item(v) for v in value)
        return self._valid_item(value)

    def _valid_item(self, value) -> bool:
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind in ("choice", "choices"):
            return isinstance(value, str) and value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind in ("int", "ints") and not isinstance(value, int):
            return False
        if not math.isfinite(value) or (self.low is not None and not self.low <= value <= self.high):
            return False
        return not self.odd or value % 2 == 1


def _number(x: float) -> str:
    if float(x).is_integer() and abs(x) < 1e5:
        return str(int(x))
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


def _shown(value) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "nothing"
    return repr(value)


def _field(spec: Spec, default=_NO_VALUE):
    """A field described by ``spec``; its default is the stage input's unless given."""
    if default is _NO_VALUE:
        default = getattr(_INPUTS[spec.stage], spec.into)
    return field(default=default, metadata={"spec": spec})


def _weight(stage: str, into: str, label: str, help: str, paper: float):
    return _field(Spec(help, "float", stage, into, 0.0, WEIGHT_LIMIT, paper=paper, panel=label, weight=True))


@dataclass(frozen=True)
class EstimateSettings:
    """The parameters of one estimate. ``EstimateSettings()`` are the shipped defaults; :meth:`paper` the paper's."""

    # the pipeline
    stages: tuple = _field(Spec("the stages to run", "choices", choices=STAGES, noun="stages", cli=True), STAGES)
    players: tuple | None = _field(Spec("the player ids to fit (default: every listed player)", "ints", low=1,
                                        high=MAX_PLAYER_ID, noun="player ids", optional=True, cli=True), None)
    # the initial stage (section IV-B)
    window: int = _field(Spec("frames in eq. 1's space-time window (1: the single-frame match of Germann et al. "
                              "2010)", "int", "initial", "window", 1, 31, odd=True, noun="frames", cli=True,
                              panel="Window"))
    hypotheses: int = _field(Spec("database hypotheses kept per camera", "int", "initial", "hypotheses", 1, 6,
                                  cli=True, panel="Hypotheses"))
    shift_iterations: int = _field(Spec("rounds of camera-shift refinement in each lift", "int", "initial",
                                        "shift_iterations", 0, 20))
    max_shift_px: float = _field(Spec("largest camera shift a lift may apply", "float", "initial", "max_shift_px",
                                      0.0, 500.0, noun="pixels"))
    flips: bool = _field(Spec("also try each camera's hypotheses relabelled left for right (Fig. 4)", "bool",
                              "initial", "flips"))
    labellings: str = _field(Spec("which left/right relabellings are tried", "choice", "initial", "labellings",
                                  choices=tuple(LABELLING_SETS)))
    prior_weight: float = _field(Spec("the database prior's weight in each frame's choice (0: the lowest E_t alone)",
                                      "float", "initial", "prior_weight", 0.0, WEIGHT_LIMIT))
    candidates: int = _field(Spec("best combinations kept per frame for the consistency stage", "int", "initial",
                                  "candidates", 1, 64))
    # the consistency stage (section IV-C, eq. 2)
    c_t: float = _weight("consistency", "t", "E_t", "Eq. 2: triangulation error of the chosen combination "
                         "(Table I: lambda_t = 0.3 on the raw E_t)", 0.3 * SCALE_T)
    c_db: float = _weight("consistency", "db", "E_DB", "Eq. 2: database prior (eq. 3; Table I: lambda_DB = 0.15 "
                          "on the raw E_DB)", 0.15 * SCALE_DB)
    c_motion: float = _weight("consistency", "motion", "Motion", "Eq. 2: motion between frames", 1.0)
    c_heading: float = _weight("consistency", "heading", "Heading", "Eq. 2: a moving player faces where he goes "
                               "(not in the paper)", 0.0)
    c_flow: float = _weight("consistency", "flow", "Flow", "Eq. 2: optical flow votes (with the flow evidence)", 1.0)
    evidence: str = _field(Spec("what links consecutive frames in the consistency stage (temporal: the 3D motion; "
                                "flow: optical flow votes too)", "choice", "consistency", choices=("temporal", "flow"), cli=True,
                                panel="Evidence"), "temporal")
    # the optimisation (section V, eq. 4)
    w_s: float = _weight("optimise", "w_s", "w_s", "Eq. 4: silhouette distance term (eq. 5)", 9.0)
    w_f: float = _weight("optimise", "w_f", "w_f", "Eq. 4: silhouette filling term (eq. 6)", 15.0)
    w_db: float = _weight("optimise", "w_db", "w_DB", "Eq. 4: database prior (eq. 3)", 0.05)
    w_rot: float = _weight("optimise", "w_rot", "w_rot", "Eq. 4: angle smoothness (eq. 7)", 0.1)
    w_p: float = _weight("optimise", "w_p", "w_p", "Eq. 4: root position smoothness (eq. 8)", 1.0)
    w_l: float = _weight("optimise", "w_l", "w_l", "Eq. 4: bone length constancy (eq. 9)", 1.0)
    iterations: int = _field(Spec("Levenberg-Marquardt iterations of the optimisation over the whole sequence",
                                  "int", "optimise", "iterations", 0, 200, cli=True, panel="Iterations"))
    stop_gain: float = _field(Spec("stop the iterations once one lowers eq. 4 by less than this share of it (0: "
                                   "run them all)", "float", "optimise", "stop_gain", 0.0, 1.0))
    refine_lengths: bool = _field(Spec("refine the player's shared bone lengths", "bool", "optimise", "lengths"))
    length_start: str = _field(Spec("where the bone lengths start: the robust median over the triangulated frames "
                                    "the cameras agree on, those proportions at the size the cameras' hypotheses "
                                    "imply (scaled), the hypotheses' own lengths, the geometric mean of the median "
                                    "and those (blend), or the mean of every frame", "choice", "optimise",
                                    "length_start", choices=("median", "scaled", "blend", "hypotheses", "mean")))
    refine_shifts: bool = _field(Spec("optimise the per-camera shifts", "bool", "optimise", "shifts"))
    cell_stride: int = _field(Spec("every how many silhouette grid cells eq. 6 samples", "int", "optimise",
                                   "cell_stride", 1, 16))
    filling_points: str = _field(Spec("what eq. 6 measures a silhouette cell's ray against: the body around its "
                                      "bones, or the paper's points (J+: joints and midpoints)", "choice", "optimise",
                                      "filling_points", choices=("bones", "joints+midpoints", "joints"),
                                      paper="joints+midpoints"))
    body_width: float = _field(Spec("the body's girth in eq. 6, as a factor on the template's (0: measured per "
                                    "player from its silhouettes)", "float", "optimise", "body_width", 0.0,
                                    MAX_BODY_WIDTH, cli=True))
    inner_depth: float = _field(Spec("eq. 5 also asks the joints and bone midpoints to lie this share of the "
                                     "body's radius inside the silhouette (0: the paper's eq. 5)", "float",
                                     "optimise", "inner_depth", 0.0, 2.0, paper=0.0))
    irls_floor: float = _field(Spec("distances (in box sides) below this are reweighted as this", "float",
                                    "optimise", "irls_floor", 0.0, 1.0))
    damping: float = _field(Spec("initial Levenberg-Marquardt damping", "float", "optimise", "damping", 0.0,
                                 WEIGHT_LIMIT))
    temporal: str = _field(Spec("what eq. 7 and 8 smooth: the change of the change from frame to frame, or the "
                                "change itself (as printed)", "choice", "optimise", "temporal",
                                choices=("acceleration", "velocity"), paper="velocity"))

    def __post_init__(self):
        for name in ("stages", "players"):  # lists from a caller are kept as tuples: the settings are frozen
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))

    @classmethod
    def default(cls) -> EstimateSettings:
        """The shipped settings (the weights tuned on the development set)."""
        return cls()

    @classmethod
    def paper(cls) -> EstimateSettings:
        """The method as printed: Table I's weights, J+ filling, frame-to-frame temporal terms."""
        return cls(**{f.name: spec.paper for f, spec in specs() if spec.has_paper})

    def validate(self, name_of: Callable[[str], str] = str) -> EstimateSettings:
        """These settings, if every field is in its range; else a SpacetimeError naming the first field that is not
        (as ``name_of(field)`` calls it, e.g. the command line's option)."""
        for f, spec in specs():
            problem = spec.problem(getattr(self, f.name))
            if problem is not None:
                raise SpacetimeError(f"{name_of(f.name)} {problem}")
        return self

    def stage_input(self, stage: str) -> dict:
        """{name in the stage's input: value} of one stage's fields."""
        return {spec.into: getattr(self, f.name) for f, spec in specs() if spec.stage == stage and spec.into}

    def initial_settings(self) -> InitialSettings:
        return InitialSettings(**self.stage_input("initial"))

    def consistency_weights(self) -> ConsistencyWeights:
        return ConsistencyWeights(**self.stage_input("consistency"))

    def optimise_settings(self) -> OptimiseSettings:
        return OptimiseSettings(**self.stage_input("optimise"))

    def weights(self, stage: str) -> dict:
        """{key: weight} of eq. 2 ("consistency") or eq. 4 ("optimise"), the keys of a weight set's file."""
        return {spec.into: getattr(self, f.name) for f, spec in specs() if spec.weight and spec.stage == stage}

    def with_weights(self, weights) -> EstimateSettings:
        """These settings with a weight set's weights (a ``tuning.Weights``: ``consistency`` and ``optimise``
        dicts of {key: weight})."""
        names = {(spec.stage, spec.into): f.name for f, spec in specs() if spec.weight}
        changes = {}
        for stage in ("consistency", "optimise"):
            for key, value in getattr(weights, stage).items():
                if (stage, key) not in names:
                    raise SpacetimeError(f"unknown {stage} weight {key!r} (known: {', '.join(self.weights(stage))})")
                changes[names[stage, key]] = value
        return replace(self, **changes)


def specs() -> list[tuple]:
    """(field, Spec) of every field of EstimateSettings, in order."""
    return [(f, f.metadata["spec"]) for f in fields(EstimateSettings)]


def spec_of(name: str) -> Spec:
    return EstimateSettings.__dataclass_fields__[name].metadata["spec"]


def weight_spec(stage: str, key: str) -> Spec | None:
    """The Spec of eq. 2's or eq. 4's weight ``key`` (a weight set's name for it), or None if there is none."""
    return next((spec for _f, spec in specs() if spec.weight and spec.stage == stage and spec.into == key), None)
