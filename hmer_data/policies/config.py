"""What a policy is made of: its kind's inputs and actions, and the sizes of its networks.

:class:`PolicyConfig` is what ``config.json`` of a saved policy holds (``ExpertPolicy.save``): one
documented, validated field per key. :func:`policy_config` builds a kind's config from the tables
below (what a kind reads and owns is fixed by the record contract; the network sizes may be
overridden, e.g. by ``hmer-train-bc --vector-embed``). :meth:`PolicyConfig.from_dict` reads the
config.json files that exist, those written before an option existed included (the option then
takes the value those policies were built with), and names the file at fault when one is not a
policy config (:class:`CheckpointError`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from hmer_data.keys import (
    ACTION_NAMES,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    MANOEUVRES,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_LIDAR_DYNAMIC,
    OBS_POSE_ERROR,
    OBS_STATE,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    Expert,
)
from hmer_data.records import RECORD_KEYS

FLAT = "flat"
POLICY_KINDS = ("nav", "pick", "place", FLAT)

# Each policy kind's inputs: feature key -> shape. An expert reads its pipeline's record, exactly
# what its phase dataset stores; flat reads the raw observations from `full`.
INPUTS: dict[str, dict[str, tuple[int, ...]]] = {
    **{e.value: dict(RECORD_KEYS[e]) for e in Expert},
    FLAT: {
        OBS_LIDAR: (LIDAR_BEAMS,),
        OBS_IMAGE_FRONT: IMAGE_SHAPE,
        OBS_STATE: (len(STATE_NAMES),),
        OBS_GOAL: (len(GOAL_NAMES),),
        OBS_POSE_ERROR: (len(POSE_ERROR_NAMES),),
    },
}
IMAGE_KEYS = (OBS_IMAGE_FRONT,)
SCAN_KEYS = (OBS_LIDAR, OBS_LIDAR_DYNAMIC)  # stacked as channels of the 1D-CNN

# Each kind's own action space (paper Sec. I: "each expert ... its specific action space"). The
# Navigation expert drives the chassis only; the lift and the clamp keep their state while it acts
# (h_dot = 0 holds the fork height, clamp = 0 keeps the latch). The rule-based navigator commands
# exactly that, so nothing is lost; a learned h_dot, however small its error, would integrate into
# fork drift over a 30 s transport and set a carried load down (HBC at 0% on v0 data, docs/results.md).
OWNED_ACTIONS: dict[str, tuple[str, ...]] = {
    "nav": ("v", "omega"),
    "pick": ACTION_NAMES,
    "place": ACTION_NAMES,
    FLAT: ACTION_NAMES,
}
HOLD_ACTION = 0.0  # the value of an action an expert does not own

# Discrete action dimensions and the env values of their classes. The lift is lower / hold / raise:
# "hold" is exact (a Gaussian mean near zero integrates into fork drift, and averages the rare
# lower/raise pulses away), and the clamp is the paper's discrete clamping trigger, learned as a
# level (open / closed) rather than as a +-1 pulse inside the env's hysteresis band.
DISCRETE_ACTIONS: dict[str, tuple[float, ...]] = {"h_dot": (-1.0, 0.0, 1.0), "clamp": (-1.0, 1.0)}

# Low-dimensional inputs through their own MLP before they meet the image or scan features. Beside
# the picker's 512 image features its state and target values were nearly ignored: a picker cloned
# on 100 demonstrations turned at a constant rate while its target's lateral offset went from -0.5 to
# +0.3 m. Embedded (128), the same data gave half the validation error (0.0087 against 0.0187) and
# 4 of 12 tuning picks against 0 (docs/notes/manoeuvres). The others are not measured yet.
VECTOR_EMBED = {"nav": 0, "pick": 128, "place": 0, FLAT: 0}
FLAT_HIDDEN = (512, 512)  # "one large network"

OPTIONS = ("hidden", "lidar_embed", "image_embed", "log_std_init", "log_std_min", "action_bins", "vector_embed")
"""The fields :func:`policy_config` may override; the others follow from the kind."""

LEGACY_DEFAULTS: dict[str, Any] = {"discrete_actions": [], "manoeuvres": [], "action_bins": 0, "vector_embed": 0}
"""What a config.json written before an option existed was built with (``continuous_actions``: every
owned action, before the discrete heads)."""


class CheckpointError(ValueError):
    """A saved policy that cannot be read (its message names the file)."""


@dataclass
class PolicyConfig:
    """One policy: the kind, what it reads and decides, and the sizes of its networks.

    The fields are the keys of the policy's ``config.json``.
    """

    kind: str
    """``nav``, ``pick``, ``place`` (an expert) or ``flat`` (the monolithic baseline)."""
    inputs: tuple[tuple[str, tuple[int, ...]], ...]
    """Feature keys and shapes, in the order the encoder reads them (``INPUTS`` of the kind)."""
    action_names: tuple[str, ...]
    """The env actions the policy owns (``OWNED_ACTIONS``); the others are held at ``HOLD_ACTION``."""
    continuous_actions: tuple[str, ...]
    """The owned actions under the Gaussian (or the binned mixture)."""
    discrete_actions: tuple[tuple[str, tuple[float, ...]], ...] = ()
    """The owned actions with a categorical head, each with its classes' env values (``DISCRETE_ACTIONS``)."""
    manoeuvres: tuple[str, ...] = ()
    """The manoeuvre head's classes (``keys.MANOEUVRES``; none for the placer and flat)."""
    hidden: tuple[int, ...] = (256, 256)
    """Widths of the actor's and the critic's hidden layers (paper Table I)."""
    lidar_embed: int = 256
    """Features of the scan 1D-CNN."""
    image_embed: int = 512
    """Features of the camera CNN."""
    log_std_init: float = -0.5
    """Initial log-std of the continuous actions (a state-independent parameter)."""
    log_std_min: float = -2.0
    """Floor of that log-std (std >= 0.135 in action units [-1, 1]): under behavioural cloning the NLL
    of near-deterministic actions would drive it to minus infinity and leave PPO nothing to explore with."""
    action_bins: int = 0
    """0: one Gaussian over the continuous actions; K > 0: a mixture on K action bins (``policies.bins``).
    The navigator and the picker switch between manoeuvres, which one Gaussian averages; measured on
    100 demonstrations and 8 epochs the mixture cloned worse (nav: validation MSE of the mode 0.0227
    against 0.0132; 5 of 20 tuning episodes against 6, collisions 6 against 3; docs/results.md), so
    no kind uses it by default."""
    vector_embed: int = 0
    """0: the low-dimensional inputs concatenated raw; N > 0: through an MLP to N features first (``VECTOR_EMBED``)."""

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"policy kind must be one of {POLICY_KINDS}, got {self.kind!r}")
        self.inputs = tuple((_name("inputs", k), _shape(k, s)) for k, s in _pairs("inputs", self.inputs))
        if not self.inputs:
            raise ValueError("inputs: a policy needs at least one input")
        if len({k for k, _ in self.inputs}) != len(self.inputs):
            raise ValueError(f"inputs: a feature key twice in {[k for k, _ in self.inputs]}")
        self.action_names = _names("action_names", self.action_names)
        unknown = set(self.action_names) - set(ACTION_NAMES)
        if unknown or not self.action_names:
            raise ValueError(f"action_names must be some of the env's {ACTION_NAMES}, got {list(self.action_names)}")
        self.continuous_actions = _names("continuous_actions", self.continuous_actions)
        self.discrete_actions = tuple(
            (_name("discrete_actions", n), _values(n, v)) for n, v in _pairs("discrete_actions", self.discrete_actions)
        )
        decided = [*self.continuous_actions, *(n for n, _ in self.discrete_actions)]
        if sorted(decided) != sorted(self.action_names):
            raise ValueError(
                f"continuous_actions {list(self.continuous_actions)} and discrete_actions {[n for n, _ in self.discrete_actions]} "
                f"must split action_names {list(self.action_names)}, each action once"
            )
        self.manoeuvres = _names("manoeuvres", self.manoeuvres)
        self.hidden = tuple(_integer("hidden", h, 1) for h in _sequence("hidden", self.hidden))
        if not self.hidden:
            raise ValueError("hidden: the heads need at least one hidden layer")
        self.lidar_embed = _integer("lidar_embed", self.lidar_embed, 1)
        self.image_embed = _integer("image_embed", self.image_embed, 1)
        self.action_bins = _integer("action_bins", self.action_bins, 0)
        self.vector_embed = _integer("vector_embed", self.vector_embed, 0)
        self.log_std_init = _real("log_std_init", self.log_std_init)
        self.log_std_min = _real("log_std_min", self.log_std_min)
        if self.manoeuvres and self.action_bins:
            raise ValueError("action bins and a manoeuvre head do not combine: the manoeuvre already separates the modes")

    @classmethod
    def for_kind(cls, kind: str, **overrides: Any) -> PolicyConfig:
        """The config of a policy of ``kind``, with the network options in ``overrides`` (None: the kind's default)."""
        if kind not in POLICY_KINDS:
            raise ValueError(f"policy kind must be one of {POLICY_KINDS}, got {kind!r}")
        unknown = set(overrides) - set(OPTIONS)
        if unknown:
            raise ValueError(f"unknown policy options {sorted(unknown)}")
        owned = OWNED_ACTIONS[kind]
        defaults: dict[str, Any] = {"vector_embed": VECTOR_EMBED[kind], **({"hidden": FLAT_HIDDEN} if kind == FLAT else {})}
        return cls(
            kind=kind,
            inputs=tuple(INPUTS[kind].items()),
            action_names=owned,
            continuous_actions=tuple(n for n in owned if n not in DISCRETE_ACTIONS),
            discrete_actions=tuple((n, DISCRETE_ACTIONS[n]) for n in owned if n in DISCRETE_ACTIONS),
            manoeuvres=tuple(MANOEUVRES[Expert(kind)]) if kind != FLAT else (),
            **{**defaults, **{k: v for k, v in overrides.items() if v is not None}},
        )

    # -- config.json ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``config.json``): the pairs as ``[key, [...]]`` lists, since the file is written with sorted keys."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: Any, source: str | Path = "policy config") -> PolicyConfig:
        """A config from its JSON form; options that predate ``data`` take the value they were built with.

        Raises :class:`CheckpointError` naming ``source`` when ``data`` is not a policy config.
        """
        if not isinstance(data, dict):
            raise CheckpointError(f"{source}: not a policy config (a JSON object), got {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise CheckpointError(f"{source}: unknown keys {unknown}; a policy config has {names}")
        legacy = {**LEGACY_DEFAULTS, "continuous_actions": data.get("action_names")}
        values = {**{k: v for k, v in legacy.items() if k not in data}, **data}
        missing = [k for k in ("kind", "inputs", "action_names") if k not in values]
        if missing:
            raise CheckpointError(f"{source}: missing keys {missing}")
        try:
            return cls(**values)
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{source}: {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> PolicyConfig:
        """Read a ``config.json``; :class:`CheckpointError` naming it when it is unreadable or not a policy config."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{path}: not a readable policy config ({e})") from None
        return cls.from_dict(data, source=path)

    # Read access by key, as the config's dict was read before it had a type (``config.get("manoeuvres")``).
    def __getitem__(self, key: str) -> Any:
        if key not in {f.name for f in fields(self)}:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in {f.name for f in fields(self)} else default


def policy_config(kind: str, **overrides: Any) -> PolicyConfig:
    """The config of a policy of ``kind`` with ``overrides`` applied (:meth:`PolicyConfig.for_kind`)."""
    return PolicyConfig.for_kind(kind, **overrides)


# -- validation of the fields' types (config.json gives lists, numbers and strings) --------------
def _sequence(field: str, value: Any) -> tuple[Any, ...]:
    if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
        raise ValueError(f"{field} must be a list, got {value!r}")
    return tuple(value)


def _pairs(field: str, value: Any) -> tuple[tuple[Any, Any], ...]:
    pairs = _sequence(field, value)
    for p in pairs:
        if not isinstance(p, list | tuple) or len(p) != 2:
            raise ValueError(f"{field} must be a list of [name, values] pairs, got {p!r}")
    return tuple((a, b) for a, b in pairs)


def _name(field: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{field}: a name must be a non-empty string, got {value!r}")
    return value


def _names(field: str, value: Any) -> tuple[str, ...]:
    names = tuple(_name(field, v) for v in _sequence(field, value))
    if len(set(names)) != len(names):
        raise ValueError(f"{field}: a name twice in {list(names)}")
    return names


def _integer(field: str, value: Any, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{field} must be an integer >= {least}, got {value!r}")
    return int(value)


def _real(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{field} must be a finite number, got {value!r}")
    return float(value)


def _shape(key: str, value: Any) -> tuple[int, ...]:
    dims = _sequence(f"inputs ({key})", value)
    if not dims:
        raise ValueError(f"inputs ({key}): a shape needs at least one dimension")
    return tuple(_integer(f"inputs ({key})", d, 1) for d in dims)


def _values(name: str, value: Any) -> tuple[float, ...]:
    vals = tuple(_real(f"discrete_actions ({name})", v) for v in _sequence(f"discrete_actions ({name})", value))
    if len(vals) < 2:
        raise ValueError(f"discrete_actions ({name}): a categorical head needs at least two classes, got {list(vals)}")
    return vals
