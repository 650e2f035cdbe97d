"""Help text for the configuration: every field of TrainConfig and its nested SimConfig,
PowerConfig and RewardConfig, with its type, default and comment, read from the dataclasses
(so the help never drifts from the code). Importing this does not import torch or Taichi."""

import dataclasses
import inspect
import re

_COMMENT = re.compile(r"^\s+(\w+)\s*:[^#]*#\s*(.*)$")


def _comments(cls) -> dict:
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    return {m.group(1): m.group(2).strip() for m in map(_COMMENT.match, lines) if m}


def _type_name(f, value):
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return type(value).__name__ if t in ("", "None") else t


def rows(cls, prefix=""):
    """(key, type, default, comment) for every leaf field of a config dataclass, nested ones as
    ``sim.reward.w_nmac``."""
    inst, notes, out = cls(), _comments(cls), []
    for f in dataclasses.fields(cls):
        value = getattr(inst, f.name)
        if dataclasses.is_dataclass(value):
            out += rows(type(value), f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, _type_name(f, value), repr(value), notes.get(f.name, "")))
    return out


def table(cls) -> str:
    r = rows(cls)
    wk, wt, wd = (max(len(x[i]) for x in r) for i in range(3))
    lines = [f"  {k:<{wk}}  {t:<{wt}}  {d:<{wd}}  {c}".rstrip() for k, t, d, c in r]
    return "\n".join(lines)
