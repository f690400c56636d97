"""The run spec's schema: every key a recipe's composed config may hold, with its type, its range and
a one-line doc, written once as typed dataclasses.

A section is a dataclass whose fields are the section's keys; each field's annotation is the key's
type and :func:`setting` holds its bounds and doc::

    seed: int = setting("the training seed", low=0, high=MAX_TRAIN_SEED, open_high=True)

The type decides the kind of value (``int``, ``float`` (finite; an int is accepted), ``bool``,
``Literal[...]`` (one of the names), ``list[int]`` / ``list[float]``, ``str``, ``Path``, ``X | None``:
null too, ``X | Literal["auto"]``: ``auto`` too, resolved by :mod:`dsmop_torchrl.train.spec.resolve`);
:func:`settings` flattens a run class into ``dotted path -> Setting`` and :func:`check_settings` applies
it to a config, naming the key, the allowed range and the value. The rules between settings (frames
per worker, buffer >= batch, ...) are :mod:`dsmop_torchrl.train.spec.rules`.

The defaults are the YAML files of recipes/config/ (what a user reads and overrides), not these
classes: the dataclasses are the schema that the composed config is checked against, never composed
by Hydra themselves. Registering them with Hydra's ConfigStore would have OmegaConf check the types
while composing, with its own messages (no range, no doc), accepting nan and inf for a float, without
``int | "auto"``, and with every algorithm's sections in every run's config.
"""
from __future__ import annotations

import functools
import math
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from numbers import Real
from os import PathLike
from pathlib import Path
from typing import Literal, Union

from dsmop_torchrl.envs.merge_ramp import DENSITY_LEVELS
from dsmop_torchrl.eval.protocol import MAX_EPISODES
from dsmop_torchrl.objectives.lagrangian import METHODS, OPTIMIZERS, PARAMETERIZATIONS
from dsmop_torchrl.train.run_logger import BACKENDS


class ConfigError(ValueError):
    """An invalid recipe configuration; the message names the offending key."""


def _number_text(v: float | None) -> str:
    """A bound as a message writes it: ``1000000`` (not ``1e+06``), ``0.5``."""
    if v is None:
        return ""
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


@dataclass(frozen=True)
class Range:
    """The values a setting may take (built from a field's type and :func:`setting`'s bounds).

    ``kind``: ``"int"``, ``"float"`` (finite; an int is accepted), ``"bool"``, ``"choice"`` (one of
    ``choices``), ``"int_list"`` / ``"float_list"`` (each item in range, ``length`` items when given),
    ``"str"`` (non-empty), ``"path"`` (a non-empty string or path), ``"mapping"``, ``"any"`` (``check``
    decides).
    ``low`` / ``high`` bound the number (or each item); ``open_low`` / ``open_high`` exclude the bound
    itself. ``none_ok``: null too; ``auto_ok``: the string ``auto`` too. ``text``: the description in
    messages instead of the generated one; ``hint``: why, after the value in a message; ``check(path, value)``: raises ``ConfigError`` for a value
    the range alone cannot judge (``kind="any"``).
    """

    kind: str
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    none_ok: bool = False
    auto_ok: bool = False
    length: int | None = None
    choices: tuple = ()
    text: str | None = None
    hint: str | None = None
    check_value: Callable[[str, object], None] | None = None

    def bounds(self) -> str:
        low, high = _number_text(self.low), _number_text(self.high)
        if self.low is not None and self.high is not None:
            return f"in {'(' if self.open_low else '['}{low}, {high}{')' if self.open_high else ']'}"
        if self.low is not None:
            return f"{'>' if self.open_low else '>='} {low}"
        if self.high is not None:
            return f"{'<' if self.open_high else '<='} {high}"
        return ""

    def describe(self) -> str:
        if self.text is not None:
            return self.text
        if self.kind == "bool":
            text = "true or false"
        elif self.kind == "choice":
            text = f"one of {list(self.choices)}"
        elif self.kind == "str":
            text = "a non-empty string"
        elif self.kind == "path":
            text = "a directory path"
        elif self.kind == "mapping":
            text = "a mapping"
        elif self.kind == "any":
            text = "a valid value"
        else:
            item = "an integer" if self.kind.startswith("int") else "a finite number"
            text = f"{item} {self.bounds()}".rstrip()
            if self.kind.endswith("_list"):
                count = f"{self.length} " if self.length is not None else ""
                text = f"a list of {count}values, each {text}"
        if self.auto_ok:
            text = f"'auto' or {text}"
        return text + (" (or null)" if self.none_ok else "")

    def _number_ok(self, value) -> bool:
        if isinstance(value, bool) or not isinstance(value, Real):
            return False
        if self.kind.startswith("int") and not isinstance(value, int):
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.open_low and value == self.low)):
            return False
        if self.high is not None and (value > self.high or (self.open_high and value == self.high)):
            return False
        return True

    def _type_ok(self, value) -> bool:
        """Whether ``value`` has the kind and bounds (``check_value`` aside)."""
        if value is None:
            return self.none_ok
        if self.auto_ok and value == "auto":
            return True
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "choice":
            return isinstance(value, str) and value in self.choices
        if self.kind == "str":
            return isinstance(value, str) and bool(value.strip())
        if self.kind == "path":
            return isinstance(value, (str, PathLike)) and bool(str(value).strip())
        if self.kind == "mapping":
            return isinstance(value, Mapping)
        if self.kind == "any":
            return True
        if self.kind.endswith("_list"):
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                return False
            if self.length is not None and len(value) != self.length:
                return False
            return all(self._number_ok(v) for v in value)
        return self._number_ok(value)

    def _value_ok(self, value) -> bool:
        if self.check_value is None or value is None:
            return True
        try:
            self.check_value("", value)
        except ConfigError:
            return False
        return True

    def accepts(self, value) -> bool:
        return self._type_ok(value) and self._value_ok(value)

    def check(self, path: str, value) -> None:
        """Raise ``ConfigError`` naming ``path``, the allowed values and ``value`` if it is outside."""
        if not self._type_ok(value):
            if self.auto_ok and isinstance(value, int) and not isinstance(value, bool):
                raise ConfigError(f"{path} must be {self.bounds()}, got {value!r}")  # a count, out of range
            raise ConfigError(f"{path} must be {self.describe()}, got {value!r}" + (f": {self.hint}" if self.hint else ""))
        if self.check_value is not None and value is not None:
            self.check_value(path, value)  # its own message


def setting(doc: str, *, low: float | None = None, high: float | None = None, open_low: bool = False,
            open_high: bool = False, length: int | None = None, choices: Sequence[str] = (), text: str | None = None,
            hint: str | None = None, check: Callable[[str, object], None] | None = None):
    """A key of a section: its one-line ``doc`` and the bounds its type leaves open (see :class:`Range`).
    ``choices`` for a ``str`` key whose names another module owns; ``check(path, value)`` for a value
    that only code can judge (the annotation then only documents the type)."""
    bounds = dict(low=low, high=high, open_low=open_low, open_high=open_high, length=length, choices=tuple(choices),
                  text=text, hint=hint, check_value=check)
    return field(metadata={"doc": doc, "bounds": bounds})


def section(doc: str):
    """A section of settings (a dataclass), with its one-line ``doc``; ``X | None``: only some
    algorithms' configs have it."""
    return field(metadata={"doc": doc, "section": True})


def _range_of(hint, bounds: dict) -> Range:
    """The :class:`Range` of a field of type ``hint`` with :func:`setting`'s ``bounds``."""
    none_ok = auto_ok = False
    if typing.get_origin(hint) in (Union, types.UnionType):
        members = list(typing.get_args(hint))
        none_ok = type(None) in members
        auto_ok = Literal["auto"] in members
        members = [m for m in members if m is not type(None) and m != Literal["auto"]]
        hint = members[0] if len(members) == 1 else hint
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    extra = dict(none_ok=none_ok, auto_ok=auto_ok)
    if bounds["check_value"] is not None and bounds["low"] is None and not bounds["choices"]:
        return Range("any", **extra, **{k: v for k, v in bounds.items() if k != "choices"})
    if origin is Literal:
        return Range("choice", choices=args, **extra, **{k: v for k, v in bounds.items() if k != "choices"})
    if hint is str and bounds["choices"]:
        return Range("choice", **extra, **bounds)
    if origin is list and args in ((int,), (float,)):
        kind = f"{args[0].__name__}_list"
    else:
        kinds = {bool: "bool", int: "int", float: "float", str: "str", Path: "path", dict: "mapping"}
        if hint not in kinds:
            raise TypeError(f"the schema has no kind for the type {hint!r}: give it a check=")
        kind = kinds[hint]
    return Range(kind, **extra, **bounds)


@dataclass(frozen=True)
class Setting:
    """One key of the schema: its dotted ``path``, its :class:`Range`, its ``doc`` and its type as written."""

    path: str
    range: Range
    doc: str
    type: str


def _section_type(hint):
    """``(dataclass, optional)`` of a section's type ``X`` or ``X | None``, else ``(None, False)``."""
    if is_dataclass(hint):
        return hint, False
    if typing.get_origin(hint) in (Union, types.UnionType):
        members = [m for m in typing.get_args(hint) if m is not type(None)]
        if len(members) == 1 and is_dataclass(members[0]):
            return members[0], True
    return None, False


def _type_name(hint) -> str:
    """A field's type as written: ``int | 'auto'``, ``list[float]``, ``Path | None``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in args)
    if origin is Literal:
        return " | ".join(repr(a) for a in args)
    if origin is not None:
        return f"{origin.__name__}[{', '.join(_type_name(a) for a in args)}]"
    return "null" if hint is type(None) else hint.__name__


@functools.cache
def settings(spec: type) -> dict[str, Setting]:
    """Every key of the run class ``spec``, flattened: ``dotted path -> Setting`` (a section's keys
    under ``section.``)."""
    out: dict[str, Setting] = {}
    hints = typing.get_type_hints(spec)
    for f in fields(spec):
        sub, _ = _section_type(hints[f.name])
        if sub is not None:
            out.update({f"{f.name}.{path}": s for path, s in settings(sub).items()})
            continue
        out[f.name] = Setting(f.name, _range_of(hints[f.name], f.metadata["bounds"]), f.metadata["doc"],
                              _type_name(hints[f.name]))
    return out


@functools.cache
def sections(spec: type) -> dict[str, tuple[type, bool, str]]:
    """The sections of the run class ``spec``: ``name -> (dataclass, optional, doc)``."""
    hints = typing.get_type_hints(spec)
    out = {}
    for f in fields(spec):
        sub, optional = _section_type(hints[f.name])
        if sub is not None:
            out[f.name] = (sub, optional, f.metadata["doc"])
    return out


def ranges(spec: type) -> dict[str, Range]:
    """``dotted path -> Range`` of every key of ``spec``."""
    return {path: s.range for path, s in settings(spec).items()}


def lookup(c: Mapping, path: str):
    """``(found, value)`` of a dotted path in a nested config."""
    node = c
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def check_settings(c: Mapping, spec: type, prefix: str = "") -> None:
    """Raise ``ConfigError`` naming the first key of ``c`` outside its range in ``spec`` (those under
    ``prefix`` only, when given). A key the config lacks is skipped: each algorithm has only its own
    sections, and the composed config decides which keys a run has."""
    for path, s in settings(spec).items():
        if path.startswith(prefix):
            found, value = lookup(c, path)
            if found:
                s.range.check(path, value)


# --- the few values only code can judge ------------------------------------------------------------------

def _check_density(path: str, value) -> None:
    if isinstance(value, str):
        if value not in DENSITY_LEVELS:
            raise ConfigError(f"{path}: unknown density level {value!r}; valid: {sorted(DENSITY_LEVELS)} or a "
                              "[lo, hi] pair")
        return
    pair = Range("float_list", 0, 1, open_low=True, length=2)
    if not pair.accepts(value) or value[0] > value[1]:
        raise ConfigError(f"{path} must be a density level {sorted(DENSITY_LEVELS)} or a [lo, hi] pair of finite "
                          f"numbers with 0 < lo <= hi <= 1 (spacing is proportional to 1/density), got {value!r}")


def _check_levels(path: str, value) -> None:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or not value:
        raise ConfigError(f"{path} must be a non-empty list of density levels {sorted(DENSITY_LEVELS)}, got {value!r}")
    unknown = [lv for lv in value if lv not in DENSITY_LEVELS]
    if unknown:
        raise ConfigError(f"{path}: unknown density level(s) {unknown}; valid: {sorted(DENSITY_LEVELS)}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{path} must not repeat a level, got {list(value)}")


# --- the sections -----------------------------------------------------------------------------------------

#: training seeds stay below this: epoch seeds are seed * 1e6 + epoch * 100 < 1e9 (the evaluation seeds' base)
MAX_TRAIN_SEED = 1000
_BELOW_ONE = dict(low=0, high=1, open_high=True)  # [0, 1)
_DISCOUNT = dict(low=0, high=1, open_low=True)  # (0, 1]
_UNIT = dict(low=0, high=1)  # [0, 1]
# Every number has a finite upper bound, orders of magnitude above any value that trains, so that
# 1e30 (an overflow in float32, a step that never lands) is refused before the run, not after it.
_LR = dict(low=0, high=1, open_low=True)  # an Adam step size: (0, 1]
_KL = dict(low=0, high=1, open_low=True)  # a KL bound per step [nats]: (0, 1]
_WEIGHT = dict(low=0, high=1000)  # a weight, gain, scale or coefficient: [0, 1000]
_POS_WEIGHT = dict(low=0, high=1000, open_low=True)  # (0, 1000]
_GRAD_NORM = dict(low=0, high=1e6, open_low=True)  # a gradient clipping norm: (0, 1e6]
_WIDTH = dict(low=1, high=65536)  # a layer width
_PASSES = dict(low=1, high=1000)  # passes over a batch, solver iterations
_ROWS = dict(low=1, high=10_000_000)  # rows of a minibatch, frames of a batch
_PROCESSES = dict(low=1, high=1024)  # worker processes, threads
_EPOCHS = dict(low=1, high=1_000_000)  # training epochs, epochs between checkpoints


@dataclass
class Checkpoint:
    every: int = setting("epochs between training checkpoints", **_EPOCHS)


@dataclass
class Env:
    id: str = setting("the gymnasium id of the scenario (dsmop/MergeRamp-v1, or -v0)")
    density: str | list[float] = setting("training density level (low | medium | high) or a [lo, hi] pair",
                                         text="a density level or a [lo, hi] pair", check=_check_density)
    config: dict = setting("MergeRampEnv overrides (rules.py checks them against MergeRampEnv.default_config)")


@dataclass
class Reward:
    w_steer: float = setting("Eq. 13's steering weight", **_WEIGHT)
    lambda_c: float = setting("Eq. 14's cost of a prohibited action", **_WEIGHT)
    xi: list[float] = setting("weights of (eff, flow, comf) in the utility and in NCR-PG (a positive sum)",
                              length=3, **_WEIGHT)
    v_max: float = setting("the utility's progress scale: this speed [m/s] -> 1", low=0, high=1000, open_low=True)
    flow_scale: float = setting("the utility's flow scale: this mismatch [m/s] -> 0", low=0, high=1000,
                                open_low=True)
    crash_penalty: float | Literal["auto"] = setting(
        "subtracted from the utility on an ego crash; auto: 1 for ppo, sac, npg, else 0", **_WEIGHT)


@dataclass
class Collector:
    workers: int | Literal["auto"] = setting("collector worker processes; auto: one per core", **_PROCESSES)
    envs_per_worker: int | Literal["auto"] = setting(
        "episodes each worker steps together; auto: resolve.resolve_envs_per_worker", low=1, high=65536)
    simulator: Literal["auto", "serial", "batched"] = setting(
        "how a worker simulates its episodes; auto: batched where it runs the env config")
    frames_per_epoch: int = setting("frames collected per epoch", low=2, high=10_000_000)
    backend: Literal["local", "ray"] = setting("local worker processes, or TorchRL's RayCollector")
    ray_address: str | None = setting(
        "backend=ray: null starts a local Ray instance, else a cluster address",
        text="null (a local Ray instance) or a Ray cluster address such as auto or host:port")


@dataclass
class Model:
    actor_hidden: list[int] = setting("the actor's hidden layer widths", **_WIDTH)
    critic_hidden: list[int] = setting("the critics' encoder widths (SAC: the Q networks' MLP)", **_WIDTH)
    latent_dim: int = setting("the critics' latent width", **_WIDTH)
    head_hidden: list[int] = setting("each value head's hidden widths", **_WIDTH)


@dataclass
class DSMOPModel(Model):
    action_embed: int = setting("DC-JEPA's action encoder width", **_WIDTH)
    predictor_hidden: list[int] = setting("DC-JEPA's latent predictor widths", **_WIDTH)


@dataclass
class Constraint:
    cost_limit: float = setting("d: the expected episodic cost allowed", low=0, high=1e6)
    tolerance: float = setting("violated beyond d + tolerance", low=0, high=1e6)
    window: int = setting("epochs of episodes in the estimate of J", low=1, high=10_000)
    z: float = setting("violated iff J - z * SE > d + tolerance", low=0, high=100)


def _check_tags(path: str, value) -> None:
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) or not all(
            isinstance(t, str) and 0 < len(t) <= 64 for t in value):
        raise ConfigError(f"{path} must be a list of W&B tags (strings of 1-64 characters), got {value!r}")


@dataclass
class Logger:
    backend: str = setting("where metrics go", choices=BACKENDS)
    wandb_mode: str = setting("wandb's mode (offline: `wandb sync` later)")
    project: str = setting("the wandb project")
    group: str | None = setting("the W&B group, so that the seeds of one method group together (null: the algo)")
    tags: list[str] = setting("the W&B run's tags", text="a list of strings", check=_check_tags)
    job_type: str = setting("the W&B job type")
    video: bool = setting("a GIF of one evaluation episode at the end")


@dataclass
class Eval:
    episodes: int = setting("evaluation episodes per density level (the evaluation seeds' layout allows "
                            f"{MAX_EPISODES})", low=1, high=MAX_EPISODES)
    levels: list[str] = setting("the density levels evaluated", text="a non-empty list of density levels",
                                check=_check_levels)
    workers: int | Literal["auto"] = setting("evaluation worker processes; auto: one per core", **_PROCESSES)
    run: bool = setting("evaluate the final policy at the end of training")


@dataclass
class Run:
    """The settings every recipe's run has (recipes/config/run.yaml and the shared groups)."""

    algo: str = setting("the algorithm: a file of recipes/config/algo/")
    seed: int = setting("the training seed", low=0, high=MAX_TRAIN_SEED, open_high=True)
    output_dir: Path = setting("the run directory (train/outputs.py)")
    resume: Path | None = setting("a run directory (or its checkpoint.pt) to continue")
    overwrite: bool = setting("replace the run already in output_dir")
    epochs: int = setting("training epochs", **_EPOCHS)
    threads: int | Literal["auto"] = setting("torch threads of the update; auto: torch's own count", **_PROCESSES)
    progress: bool = setting("a progress bar")
    checkpoint: Checkpoint = section("training checkpoints")
    env: Env = section("the scenario")
    reward: Reward = section("MultiObjectiveReward: Eq. 11-14 and the utility")
    collector: Collector = section("how episodes are collected")
    model: Model = section("the actor and the critics' widths")
    constraint: Constraint = section("the cost constraint and its check")
    logger: Logger = section("the run's logger")
    eval: Eval = section("the final evaluation (Table I's protocol)")


@dataclass
class DSMOPCritic:
    lr: float = setting("Adam step size of the critic and DC-JEPA", **_LR)
    k_v: int = setting("K_v: passes over the batch per epoch", **_PASSES)
    minibatch: int = setting("rows per minibatch", **_ROWS)
    gamma: float = setting("discount", **_DISCOUNT)
    lmbda: float = setting("GAE lambda", **_UNIT)
    cost_lmbda: float | None = setting("the cost head's GAE lambda (null: lmbda)", **_UNIT)
    target_keep: float = setting("lagged target: phi_targ <- keep phi_targ + (1 - keep) phi", **_BELOW_ONE)
    reward_scale: list[float] = setting("per-head scale (eff, flow, comf, cost)", length=4, **_WEIGHT)
    head_rewards: Literal[
        "raw", "absorbing",
    ] = setting("what the objective heads learn (objectives/shaping.py's HeadRewards)")
    max_grad_norm: float = setting("gradient clipping norm", **_GRAD_NORM)


@dataclass
class Jepa:
    coef: float = setting("lambda_JEPA of Eq. 18", **_WEIGHT)
    tau: float = setting("Eq. 16's EMA of the target encoder, per minibatch step", **_BELOW_ONE)


@dataclass
class Updater:
    max_kl: float = setting("eps0 of Eq. 3: the step's KL bound", **_KL)
    psi1: float = setting("NCR-PG's psi1", **_WEIGHT)
    psi2: float = setting("NCR-PG's pull towards the consensus gradient v0", **_WEIGHT)
    cg_iters: int = setting("conjugate-gradient iterations", **_PASSES)
    cg_damping: float = setting("Fisher damping", **_WEIGHT)
    line_search_steps: int = setting("backtracking line-search steps (halving: 100 reach 1e-30)", low=1, high=100)
    reuse_batches: int = setting("batches the policy step learns from (V-trace weights)", low=1, high=1000)
    scalarized_cost_weight: float = setting("dsmop_no_dsrmopo: A = sum xi_i A_i - w A_cost", **_WEIGHT)


@dataclass
class DSMOPRun(Run):
    """A run of recipes/merge_dsmop.py: any algo file with DSMOP-Drive's sections (dsmop, its ablations)."""

    model: DSMOPModel = section("the actor, the critic and DC-JEPA's widths")
    critic: DSMOPCritic = section("policy evaluation (Eq. 1-2) + DC-JEPA (Eq. 15-18)")
    jepa: Jepa = section("DC-JEPA")
    updater: Updater = section("NCR-PG (Eq. 3-9) and constraint rectification (Eq. 10)")


@dataclass
class ValueCritic:
    lr: float = setting("Adam step size", **_LR)
    gamma: float = setting("discount", **_DISCOUNT)
    lmbda: float = setting("GAE lambda", **_UNIT)
    epochs: int = setting("passes over the batch", **_PASSES)
    minibatch: int = setting("rows per minibatch", **_ROWS)
    max_grad_norm: float = setting("gradient clipping norm", **_GRAD_NORM)


@dataclass
class PPO:
    lr: float = setting("Adam step size", **_LR)
    epochs: int = setting("passes over the batch", **_PASSES)
    minibatch: int = setting("rows per minibatch", **_ROWS)
    clip_epsilon: float = setting("the ratio's clip (1: ratios in [0, 2])", low=0, high=1, open_low=True)
    entropy_coeff: float = setting("entropy bonus", **_WEIGHT)
    normalize_advantage: bool = setting("normalize advantages per minibatch")
    max_grad_norm: float = setting("gradient clipping norm", **_GRAD_NORM)


@dataclass
class TRPO:
    max_kl: float = setting("the step's KL bound", **_KL)
    cg_iters: int = setting("conjugate-gradient iterations", **_PASSES)
    cg_damping: float = setting("Fisher damping", **_WEIGHT)
    line_search_steps: int = setting("backtracking line-search steps (halving: 100 reach 1e-30)", low=1, high=100)


@dataclass
class SAC:
    lr: float = setting("Adam step size of the actor, Q critics, alpha and cost critic", **_LR)
    gamma: float = setting("discount", low=0, high=1, open_low=True, open_high=True)
    batch_size: int = setting("rows per gradient step", **_ROWS)
    buffer_size: int = setting("replay buffer frames (>= batch_size)", low=1, high=100_000_000)
    utd_ratio: float = setting("gradient steps per collected frame", low=0, high=1000, open_low=True)
    tau: float = setting("SoftUpdate of the target Q networks", **_DISCOUNT)
    num_qvalue_nets: int = setting("Q networks", low=1, high=100)
    alpha_init: float = setting("initial entropy coefficient", **_POS_WEIGHT)
    target_entropy_weight: float = setting("target entropy = weight x log(actions) (1: the uniform policy's)",
                                           **_UNIT)
    max_grad_norm: float = setting("gradient clipping norm", **_GRAD_NORM)
    warmup_frames: int = setting("frames in the buffer before the first gradient step", low=0, high=1_000_000_000)


@dataclass
class NCR:
    head_rewards: Literal[
        "absorbing",
    ] = setting("what NCR-SAC's objective heads learn")
    psi2: float = setting("NCR-PG's pull towards the consensus gradient (psi1 = 0)", **_POS_WEIGHT)


@dataclass
class Lagrangian:
    method: str = setting("gradient (dual ascent) or pid (PID Lagrangian)", choices=METHODS)
    init: float = setting("initial multiplier", low=0, high=1e6)
    optimizer: str = setting("the multiplier's optimizer", choices=OPTIMIZERS)
    lr: float = setting("the multiplier's step size", low=0, high=100, open_low=True)
    betas: list[float] = setting("Adam's betas", length=2, **_BELOW_ONE)
    parameterization: str = setting("projection (max(0, .)) or softplus", choices=PARAMETERIZATIONS)
    upper_bound: float | None = setting("the multiplier's cap (null: none)", low=0, high=1e6, open_low=True)
    kp: float = setting("PID proportional gain", **_WEIGHT)
    ki: float = setting("PID integral gain", **_WEIGHT)
    kd: float = setting("PID derivative gain", **_WEIGHT)
    pid_ema: float = setting("PID EMA of the violation", **_BELOW_ONE)
    d_delay: int = setting("PID derivative delay in epochs", low=1, high=10_000)


@dataclass
class BaselineRun(Run):
    """A run of recipes/merge_baselines.py: each algorithm has some of the optional sections."""

    success_end: Literal["terminal", "absorbing"] = setting("how a success ends the utility's return")
    critic: ValueCritic | None = section("V critics (ppo, ppo_lag, npg, crpo)")
    ppo: PPO | None = section("ClipPPOLoss (ppo, ppo_lag)")
    trpo: TRPO | None = section("the natural-gradient step (npg, crpo)")
    sac: SAC | None = section("discrete SAC (sac, sac_lag, ncr_sac)")
    ncr: NCR | None = section("NCR-SAC's heads and consensus pull")
    lagrangian: Lagrangian | None = section("the multiplier (ppo_lag, sac_lag)")


#: the run class of each recipe (recipes/<name>.py)
RUN_SPECS: dict[str, type] = {"merge_dsmop": DSMOPRun, "merge_baselines": BaselineRun}
