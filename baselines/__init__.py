"""Conflict resolvers behind one interface, for comparison with the learned policy.

A resolver is a policy for ``fe3lite.rollout.run``: ``resolver(sim) -> int64 tensor (B,)`` of
action indices, computed with batched torch ops from the simulator's buffers (no Python
loop over scenarios). Each has a ``name`` and ``describe()`` (its settings, for result files).

| name         | what it does                                                              |
|--------------|---------------------------------------------------------------------------|
| ``none``     | fly the route (offset 0)                                                  |
| ``mvp``      | Modified Voltage Potential, heading-only, ownship-only (``baselines.mvp``) |
| ``exhaustive`` | best constant offset by batched search of all 91 (``baselines.exhaustive``) |
| ``optimal``  | best single turn, 0.5 deg offsets, switch time in 0.1 s steps: the physical-limit reference (``baselines.optimal``) |
| ``shield``   | the geometric shield alone: the safe course nearest the route (``baselines.shield``) |
| ``ddqn``     | greedy policy of a trained checkpoint (``rl.policy``); ``ddqn:shield=on``: among the courses the geometric shield leaves (``baselines.shield``) |

``make("mvp:margin=1.1,quantise=nearest")`` builds a resolver from a spec string (the CLI's
form): a name, optionally followed by ``:`` and comma-separated ``field=value`` settings of
its config dataclass; ``make("ddqn", checkpoint=path)`` for a checkpoint, and
``make("ddqn:shield=on,horizon_s=90", checkpoint=path)`` for it shielded (``ShieldConfig`` fields;
``shield=auto``, the default, shields a checkpoint trained with ``TrainConfig.shield``).
"""

import dataclasses
from types import SimpleNamespace

from fe3lite.config import ConfigError

from .exhaustive import Exhaustive, ExhaustiveConfig
from .mvp import MVP, MVPConfig
from .optimal import Optimal, OptimalConfig
from .shield import NearestSafe, ShieldConfig
from .simple import DDQN, NoResolution

RESOLVERS = ("none", "mvp", "exhaustive", "optimal", "shield", "ddqn")
_CONFIGS = {"mvp": (MVP, MVPConfig), "exhaustive": (Exhaustive, ExhaustiveConfig), "optimal": (Optimal, OptimalConfig),
            "shield": (NearestSafe, ShieldConfig), "ddqn": (DDQN, ShieldConfig)}


def _parse_value(field, text):
    """A CLI value for a config field, by the field's type (int, str, or float / optional float)."""
    if text.lower() in ("none", "null"):
        return None
    try:
        if field.type is int:
            return int(text)
        if field.type is str:
            return text
        return float(text)
    except ValueError:
        raise ValueError(f"resolver setting {field.name}={text!r} is invalid: expected a number") from None


def parse_spec(spec: str):
    """'name[:field=value,...]' -> (name, {field: value}); raises naming what is allowed."""
    if not isinstance(spec, str):
        raise TypeError(f"resolver spec: expected a string such as 'mvp' or 'mvp:margin=1.1', got "
                        f"{type(spec).__name__}; available: {', '.join(RESOLVERS)}")
    name, _, rest = spec.partition(":")
    if name not in RESOLVERS:
        raise ValueError(f"resolver {name!r} is unknown; available: {', '.join(RESOLVERS)}")
    settings = {}
    if rest:
        if name not in _CONFIGS:
            raise ValueError(f"resolver {name!r} takes no settings (got {rest!r})")
        fields = {f.name: f for f in dataclasses.fields(_CONFIGS[name][1])}
        if name == "ddqn":      # the shield's switch besides its ShieldConfig fields
            fields["shield"] = SimpleNamespace(name="shield", type=str)
        for item in rest.split(","):
            key, eq, val = item.partition("=")
            if not eq or key not in fields:
                raise ValueError(f"resolver setting {item!r} is invalid: expected field=value with field one of "
                                 f"{sorted(fields)}")
            settings[key] = _parse_value(fields[key], val)
    return name, settings


def ddqn_settings(settings: dict):
    """A ddqn spec's settings -> (shield "auto" / "on" / "off", ShieldConfig or None where no field
    is given); raises naming the field."""
    settings = dict(settings)
    shield = settings.pop("shield", "auto")
    if shield not in ("auto", "on", "off"):
        raise ValueError(f"resolver setting shield={shield!r} is invalid: must be 'auto' (as trained), 'on' or 'off'")
    if settings and shield == "off":
        raise ValueError(f"resolver settings {sorted(settings)} need shield=on (or auto)")
    try:
        return shield, (ShieldConfig(**settings) if settings else None)   # None: the checkpoint's (or the default)
    except TypeError as e:
        raise ConfigError(f"ShieldConfig: {e}") from None


def make(spec: str, *, checkpoint=None, device="cpu"):
    """Build a resolver from a spec string (see module docstring)."""
    name, settings = parse_spec(spec)
    if name == "none":
        return NoResolution()
    if name == "ddqn":
        if checkpoint is None:
            raise ValueError("resolver 'ddqn' needs checkpoint=<path to a rl.policy checkpoint>")
        shield, config = ddqn_settings(settings)
        return DDQN(checkpoint, device=device, shield=shield, shield_config=config)
    cls, cfg_cls = _CONFIGS[name]
    try:
        return cls(cfg_cls(**settings))
    except TypeError as e:
        raise ConfigError(f"{cfg_cls.__name__}: {e}") from None


__all__ = ["DDQN", "MVP", "RESOLVERS", "Exhaustive", "ExhaustiveConfig", "MVPConfig", "NearestSafe", "NoResolution",
           "Optimal",
           "OptimalConfig", "ShieldConfig", "make",
           "parse_spec"]
