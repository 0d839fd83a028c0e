"""What a tuning run is: :class:`TuneSpec`, nested by concern, and its JSON form (``run.json``'s settings).

A spec holds the controller and six sections, each a frozen dataclass with its defaults declared on
it: the members the gains must hold on (:class:`MemberSpec`), the random tasks beside them
(:class:`TaskSpec`), the loss (:class:`LossSpec`), the tuned gain entries and their bounds
(:class:`ParamSpec`), the optimiser and its budget (:class:`OptimiserSpec`) and the curriculum
(:class:`Curriculum`); the loop is ``loop`` (:class:`TuneLoop`: the loop and its noise keys).
:func:`tuning.run.tune` runs one; :func:`tuning.options.tune_spec` builds one from ``fjsac-tune``'s
options with their defaults and checks every value.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from fjsac_jax.config import SimConfig
from fjsac_jax.loop import LoopSpec

#: The integration step of every tune (SPEC §6; fjsac-tune has no --dt).
DT = SimConfig().dt
#: Key streams of a noisy loop's draws (see fjsac_jax.loop.member_keys): train sample s, guards, held-out.
TRAIN_KEY_STREAM, GUARD_KEY_STREAM, HELD_OUT_KEY_STREAM = 100, 200, 300
#: Default optimiser steps per method (CMA-ES: generations).
DEFAULT_ITERATIONS = {"population": 60, "adam": 120, "cmaes": 150}
#: Default peak learning rate (log-gain units) of each method; for CMA-ES its initial step size σ₀.
DEFAULT_LR = {"population": 0.6, "adam": 0.2, "cmaes": 0.3}
#: The log sweep of the stable stiffness edge of the held-out check: range [N·m/rad] and points.
EDGE_SWEEP = (10.0, 10000.0, 31)


@dataclasses.dataclass(frozen=True)
class MemberSpec:
    """What the gains must hold on: stiffness values or an uncertainty box, the paths, the arm.

    Attributes:
        k_range: the stiffness range tuned for [N·m/rad] (None with ``uncertain``).
        train_k: train stiffness values; eval_k: held-out values; guard_k: constraint-only members.
        paths: the paths tuned on (``--path`` values); eval_paths: the held-out paths.
        plant: the ``--plant`` file of the arm (None: SPEC §1's).
        edge_sweep: ``[lo, hi, n]`` of the stable-stiffness-edge sweep.
        uncertain: the box of ``--uncertain`` (None: stiffness only); uncertain_from: its source.
        train_samples, eval_samples: plants drawn from the box; samples: the drawn plants.
    """

    k_range: list[float] | None = None
    train_k: list[float] | None = None
    eval_k: list[float] | None = None
    guard_k: list[float] | None = None
    paths: list[str] = dataclasses.field(default_factory=lambda: ["square"])
    eval_paths: list[str] = dataclasses.field(default_factory=list)
    plant: str | None = None
    edge_sweep: list[float] = dataclasses.field(default_factory=lambda: list(EDGE_SWEEP))
    uncertain: dict[str, list[float]] | None = None
    uncertain_from: dict[str, Any] | None = None
    train_samples: int | None = None
    eval_samples: int | None = None
    samples: dict[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Random tasks besides the members: random polylines of the square's family, each at a drawn plant.

    Attributes:
        random_paths: train tasks (a random path at a plant drawn from the range or the box, with its
            own noise keys on a noisy loop).
        random_guards: random paths at the softest guard stiffness that enter only the constraints
            (divergence, peak torque): a margin on paths of other corners without training on them.
        task_pool: a pool of this many random tasks from which ``random_paths`` are drawn afresh every
            step (0: the ``random_paths`` tasks are fixed for the run).
        validation_tasks: tasks drawn the same way from streams of their own, on which the returned
            gains are selected (0: the best train loss is returned).
    """

    random_paths: int = 0
    random_guards: int = 0
    task_pool: int = 0
    validation_tasks: int = 0


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """The loss: its weights, how the members' losses combine, the requirements, the simulated horizon.

    Attributes:
        weights: the loss weights (:class:`tuning.LossWeights` fields).
        aggregate: how the members' losses combine (``cvar``, ``softmax``, ``mean``, ``max``).
        cvar_alpha: CVaR level; softmax_temperature: softmax sharpness.
        require: the user's requirements (``--require``), checked on every path.
        duration: the horizon [s]; save_every: rows recorded for the loss; beta: reference feed-in.
    """

    weights: dict[str, float] = dataclasses.field(default_factory=lambda: _default_weights())
    aggregate: str = "cvar"
    cvar_alpha: float = 0.6
    softmax_temperature: float = 10.0
    require: dict[str, Any] = dataclasses.field(default_factory=dict)
    duration: float = 60.0
    save_every: int = 10
    beta: float = 0.0

    def aggregation(self):
        """The :class:`tuning.aggregate.Aggregation` of the members' losses."""
        from .aggregate import Aggregation

        return Aggregation(self.aggregate, self.softmax_temperature, self.cvar_alpha)


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """The tuned gain entries and their box.

    Attributes:
        init_gains: the start's gains file (None: the paper's).
        tune: the tuned gain entries (None: all); freeze: entries kept; tie: entries tied together
            (by default the x and y entries of every gain, as the paper's are, and the two joints' K_v:
            untied, the tuner fits the tuned path's geometry, ``docs/tuner_research.md``).
        kv_floor: ``"auto"``, None or a K_v floor [N·m·s/rad]; span: the box around the start (×/÷).
    """

    init_gains: str | None = None
    tune: list[str] | None = None
    freeze: list[str] = dataclasses.field(default_factory=list)
    tie: list[str] = dataclasses.field(default_factory=lambda: ["axes", "joints"])
    kv_floor: str | float | None = "auto"
    span: float = 20.0


@dataclasses.dataclass(frozen=True)
class OptimiserSpec:
    """The optimiser and its budget.

    Attributes:
        method: ``population``, ``adam`` or ``cmaes``; chains: Adam chains of the population.
        iterations: optimiser steps (CMA-ES: generations); time_budget: seconds, or None.
        lr: peak learning rate in log-gain units (CMA-ES: initial σ).
        checkpoint_every: steps between checkpoints.
        validate_every: steps between validation checks; patience: checks without improvement
            before the run stops (0: never).
        pareto: torque-weight runs of ``--pareto``.
    """

    method: str = "population"
    chains: int = 4
    iterations: int = DEFAULT_ITERATIONS["population"]
    time_budget: float | None = None
    lr: float = DEFAULT_LR["population"]
    checkpoint_every: int = 5
    validate_every: int = 5
    patience: int = 0
    pareto: int = 0

    @classmethod
    def of(cls, method: str = "population", **changes: Any) -> OptimiserSpec:
        """The spec of ``method`` with its own default steps and learning rate, then ``changes``."""
        defaults = {"iterations": DEFAULT_ITERATIONS.get(method, cls.iterations), "lr": DEFAULT_LR.get(method, cls.lr)}
        return cls(method=method, **{**defaults, **changes})


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """On a sampled loop, a first stage on the ideal loop whose gains start the tune on the stated loop.

    Attributes:
        ideal_first: the first stage's steps (0: no curriculum).
        ideal_stage: the fields the first stage sets otherwise than the spec, by name (it trains on the
            tuned paths alone, with the K_v floor and the plain guards), None: none.
    """

    ideal_first: int = 0
    ideal_stage: dict[str, Any] | None = None


#: The sections of a spec and their classes.
SECTIONS = {"members": MemberSpec, "tasks": TaskSpec, "loss": LossSpec, "parametrisation": ParamSpec,
            "optimiser": OptimiserSpec, "curriculum": Curriculum}
#: The section each section field lives in (field names are unique across sections).
SECTION_OF = {f.name: section for section, cls in SECTIONS.items() for f in dataclasses.fields(cls)}
#: The spec's own fields besides its sections.
_TOP = ("controller", "seed", "loop", "quick")
#: Fields every older, flat ``run.json`` has; the fields it may lack, with the value they then had.
_FLAT_REQUIRED = ("controller", "train_k", "eval_k", "iterations", "weights", "paths", "eval_paths", "method")
_FLAT_ADDED = {"time_budget": None, "require": {}, "tie": [], "kv_floor": None, "plant": None, "ideal_first": 0,
               "random_paths": 0, "validation_tasks": 0, "validate_every": 5, "patience": 0, "random_guards": 0,
               "ideal_stage": None, "task_pool": 0, "loop": None, "uncertain_from": None, "train_samples": None,
               "eval_samples": None, "samples": None}


@dataclasses.dataclass(frozen=True, eq=False)
class TuneLoop:
    """The loop a run tunes on and its noise keys; ``TuneLoop()`` is the ideal loop of SPEC §6.

    Attributes:
        spec: the loop (rate, delay, noise, disturbance, limits).
        noise_samples: noise keys per train member (fixed: common random numbers).
        seed: the seed of every member's keys.
        key_streams: the key streams of the members: ``{"train": [one per sample], "guard": g, "held_out": h}``.
        k_v_sampling_limit: the sampled motor-damping loop's K_v limit on the lighter motor [N·m·s/rad]
            (the start takes half of it).
    """

    spec: LoopSpec = dataclasses.field(default_factory=LoopSpec)
    noise_samples: int = 1
    seed: int = 0
    key_streams: dict[str, Any] | None = None
    k_v_sampling_limit: float | None = None

    def __eq__(self, other: object) -> bool:
        """Equal where their JSON forms are."""
        return isinstance(other, TuneLoop) and self.to_json() == other.to_json()

    __hash__ = None

    def to_json(self) -> dict[str, Any] | None:
        """``run.json``'s ``loop``: the loop's fields (``LoopSpec.to_json``) and its keys' (None: the ideal loop)."""
        if self.spec.ideal:
            return None
        return {**self.spec.to_json(), "noise_samples": self.noise_samples,
                "k_v_sampling_limit": self.k_v_sampling_limit, "seed": self.seed, "key_streams": self.key_streams}

    @classmethod
    def from_json(cls, data: dict[str, Any] | None) -> TuneLoop:
        """The loop of :meth:`to_json`'s form (None: the ideal loop).

        Raises:
            ValueError: for a loop that is not a JSON object.
        """
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ValueError(f"settings loop must be a JSON object or null, got {type(data).__name__}")
        return cls(LoopSpec.from_json(data), int(data.get("noise_samples", 1)), int(data.get("seed", 0)),
                   data.get("key_streams"), data.get("k_v_sampling_limit"))


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """One tuning run, complete: the controller, the loop and the six sections.

    Its JSON form (:meth:`to_json`) is the ``settings`` object of ``run.json``; :meth:`from_json`
    reads it back (``TuneSpec.from_json(spec.to_json()) == spec``), and reads an older, flat one.
    Build one with :func:`tuning.tune_spec`, which fills in the defaults and checks every value.

    Attributes:
        controller: ``"DSAC"`` or ``"DMSAC"``.
        seed: seed of the jitter, CMA-ES, the samples, the random tasks and the loop's keys.
        loop: the loop and its noise keys (:class:`TuneLoop`; ``TuneLoop()``: the ideal loop).
        quick: the tiny run of the tests.
    """

    controller: str = "DSAC"
    seed: int = 0
    members: MemberSpec = dataclasses.field(default_factory=MemberSpec)
    tasks: TaskSpec = dataclasses.field(default_factory=TaskSpec)
    loss: LossSpec = dataclasses.field(default_factory=LossSpec)
    parametrisation: ParamSpec = dataclasses.field(default_factory=ParamSpec)
    optimiser: OptimiserSpec = dataclasses.field(default_factory=OptimiserSpec)
    curriculum: Curriculum = dataclasses.field(default_factory=Curriculum)
    loop: TuneLoop = dataclasses.field(default_factory=lambda: TuneLoop())
    quick: bool = False

    def __post_init__(self) -> None:
        """A loop given in its JSON form (or None, the ideal loop) is read into a :class:`TuneLoop`."""
        if not isinstance(self.loop, TuneLoop):
            object.__setattr__(self, "loop", TuneLoop.from_json(self.loop))

    def to_json(self) -> dict[str, Any]:
        """The JSON-ready settings (``run.json``'s ``settings``), one object per section."""
        def part(name: str) -> Any:
            value = getattr(self, name)
            return value.to_json() if name == "loop" else dataclasses.asdict(value) if name in SECTIONS else value

        return {f.name: part(f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_json(cls, data: Any) -> TuneSpec:
        """A spec from :meth:`to_json`'s form, or from an older ``run.json``'s flat settings.

        Raises:
            ValueError: naming what is missing or unknown.
        """
        if not isinstance(data, dict):
            raise ValueError(f"settings must be a JSON object, got {type(data).__name__}")
        if "members" not in data:
            return cls.from_fields(**_flat(data))
        unknown = sorted(set(data) - set(_TOP) - set(SECTIONS))
        if unknown:
            raise ValueError(f"unknown settings {', '.join(unknown)}")
        missing = sorted({"controller", *SECTIONS} - set(data))
        if missing:  # what to_json always writes: a file without it is not one of its runs
            raise ValueError(f"settings lack {', '.join(missing)}")
        parts = {}
        for section, part in SECTIONS.items():
            values = data[section]
            if not isinstance(values, dict):
                raise ValueError(f"settings {section} must be a JSON object, got {type(values).__name__}")
            names = {f.name for f in dataclasses.fields(part)}
            unknown = sorted(set(values) - names)
            if unknown:
                raise ValueError(f"unknown settings {section}.{', '.join(unknown)}")
            parts[section] = part(**values)
        return cls(**{k: data[k] for k in _TOP if k in data}, **parts)

    @classmethod
    def from_fields(cls, **fields: Any) -> TuneSpec:
        """A spec from its fields by name, each put into its section (the rest at the sections' defaults).

        Raises:
            ValueError: for a name that is no field of a spec.
        """
        return cls().replace(**fields)

    def replace(self, **changes: Any) -> TuneSpec:
        """A copy with some fields changed, by name (``spec.replace(iterations=10, loop=None)``).

        Raises:
            ValueError: for a name that is no field of a spec.
        """
        top: dict[str, Any] = {}
        parts: dict[str, dict[str, Any]] = {}
        for name, value in changes.items():
            if name in SECTION_OF:
                parts.setdefault(SECTION_OF[name], {})[name] = value
            elif name in _TOP:
                top[name] = value
            else:
                raise ValueError(f"unknown tuning setting {name!r}; allowed: {sorted([*_TOP, *SECTION_OF])}")
        sections = {s: dataclasses.replace(getattr(self, s), **v) for s, v in parts.items()}
        return dataclasses.replace(self, **top, **sections)

    @property
    def sampled(self) -> bool:
        """Whether the run tunes on a sampled loop (``loop``), not on the ideal loop of SPEC §6."""
        return not self.loop.spec.ideal

    def sim_config(self) -> SimConfig:
        """The :class:`fjsac_jax.SimConfig` of the tuning loss (the loop's control period and delay included)."""
        return SimConfig(duration=self.loss.duration, controller=self.controller, save_every=self.loss.save_every,
                         beta=self.loss.beta, control_period=self.loop.spec.control_period, delay=self.loop.spec.delay)


def _default_weights() -> dict[str, float]:
    from .losses import LossWeights

    return LossWeights()._asdict()


def _flat(data: dict[str, Any]) -> dict[str, Any]:
    """The fields of an older, flat ``run.json``'s settings, checked and completed."""
    missing = sorted(set(_FLAT_REQUIRED) - set(data))
    if missing:
        raise ValueError(f"settings lack {', '.join(missing)}")
    unknown = sorted(set(data) - set(SECTION_OF) - set(_TOP))
    if unknown:
        raise ValueError(f"unknown settings {', '.join(unknown)}")
    return {**_FLAT_ADDED, **data}
