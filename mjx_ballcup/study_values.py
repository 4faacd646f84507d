"""A study's values: a grid's combinations or named values, each field's text typed by its config field.

``values_of(cfg, {"phase_b.strategy.sigma": ["0.5", "0:100:5"], "phase_b.samples": [8, 16]})`` gives every
combination as a :class:`Value` (its label, its dotted changes, its config); ``values_from(cfg, {name: {field:
value}})`` gives named values. A number for a tuple field (a strategy's ``sigma``) scales the base config's
numbers; components are joined by ':'. A bad field or value is a ConfigError naming it; two values giving the same
config are refused.
"""

from __future__ import annotations

import dataclasses
import itertools
import types
import typing
from typing import NamedTuple

import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import physics as physics_lib

NOT_SWEPT = ("seed", "seeds")  # the seeds are the study's other axis (``seeds``)


class Value(NamedTuple):
    index: int
    label: str  # "phase_b.strategy.sigma=x0.5, phase_b.samples=8"
    changes: dict  # dotted field -> value, as given to config.override
    config: config_lib.Config


def _field(name: str) -> str:
    return name.strip().lstrip("-").replace("-", "_")


def _parse_one(field: str, text: str, hint, base):
    """One grid value of ``field`` from its text, by the field's type; a number for a tuple field scales ``base``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)

    def number(t, kind=float):
        try:
            v = kind(t)
        except ValueError:
            raise config_lib.ConfigError(f"--grid {field}: expected {'a whole number' if kind is int else 'a number'}, "
                                         f"got {t!r}") from None
        if kind is float and not np.isfinite(v):
            raise config_lib.ConfigError(f"--grid {field}: {t!r} is not a finite number")
        return v

    if hint is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise config_lib.ConfigError(f"--grid {field}: expected true or false, got {text!r}")
        return text.lower() in ("true", "1"), text
    if hint in (int, float):
        return number(text, hint), text
    if origin is tuple:
        if ":" in text:
            return tuple(number(t) for t in text.split(":")), text
        x = number(text)
        return tuple(x * b for b in base), f"x{text}"  # a scale of the base config's numbers
    if origin in (typing.Union, types.UnionType) and float in args:
        if ":" in text:
            return tuple(number(t) for t in text.split(":")), text
        return number(text), text
    if origin in (typing.Union, types.UnionType):
        return (None if text in ("", "none", "None") else text), text
    return text, text


def parse_grid(items) -> dict:
    """``["FIELD=V1,V2", ...]`` (the command line's ``--grid``) as {dotted field: ["V1", "V2"]}."""
    grid = {}
    for item in items:
        if "=" not in item:
            raise config_lib.ConfigError(f"--grid {item!r}: expected FIELD=V1,V2,...")
        name, vals = item.split("=", 1)
        field = _field(name)
        if field in grid:
            raise config_lib.ConfigError(f"--grid {field} given twice")
        texts = [t.strip() for t in vals.split(",")]
        if any(not t for t in texts):
            raise config_lib.ConfigError(f"--grid {field}: empty value in {vals!r}")
        grid[field] = texts
    return grid


def parse_values(items) -> dict:
    """``[["NAME", "FIELD=V", ...], ...]`` (the command line's ``--value``) as {NAME: {dotted field: "V"}}."""
    out = {}
    for name, *sets in items:
        if "=" in name:
            raise config_lib.ConfigError(f"--value {name!r}: a value starts with its name, then FIELD=V ...")
        if name in out:
            raise config_lib.ConfigError(f"--value {name} given twice")
        changes = {}
        for item in sets:
            if "=" not in item:
                raise config_lib.ConfigError(f"--value {name}: expected FIELD=V, got {item!r}")
            field, text = item.split("=", 1)
            changes[_field(field)] = text.strip()
        out[name] = changes
    return out


def _typed(cfg: config_lib.Config, grid: dict) -> dict:
    """{field: [(value, label)]}: each value typed by its field (text parsed; tuple components joined by ':', e.g.
    ``0:300:15``; one number for a tuple field scales the base config's), ConfigError naming a bad field or value."""
    leaves = config_lib.leaves(cfg)
    if not grid:
        raise config_lib.ConfigError("a sweep needs at least one --grid FIELD=V1,V2,...")
    out = {}
    for field, vals in grid.items():
        field = _field(field)
        if field in NOT_SWEPT or field.startswith("evaluation."):
            raise config_lib.ConfigError(f"--grid {field}: not a setting a sweep varies (the seeds are --seeds, the "
                                         "noise levels --evaluation.noise-scales, the test starts the same for all)")
        if field not in leaves:
            raise config_lib.ConfigError(f"--grid: unknown setting {field!r}")
        vals = list(vals)
        if not vals:
            raise config_lib.ConfigError(f"--grid {field}: no values")
        base, hint = leaves[field]
        out[field] = [_parse_one(field, x if isinstance(x, str) else repr(x), hint, base)
                      if isinstance(x, str) or (typing.get_origin(hint) is tuple and isinstance(x, int | float))
                      else (x, str(x)) for x in vals]
    return out


def values_of(cfg: config_lib.Config, grid: dict) -> list[Value]:
    """Every combination of the grid's values (the first field varies slowest), as configs of the study."""
    grid = _typed(cfg, grid)
    return _distinct(cfg, [(", ".join(f"{f}={lab}" for f, (_, lab) in zip(grid, combo, strict=True)),
                            {f: v for f, (v, _) in zip(grid, combo, strict=True)})
                           for combo in itertools.product(*grid.values())], "values of the grid")


def _distinct(cfg: config_lib.Config, labelled: list, what: str) -> list[Value]:
    """[(label, typed changes)] as the study's values (configs with the physics resolved); ConfigError when two give
    the same config."""
    out = []
    for i, (label, changes) in enumerate(labelled):
        vcfg = config_lib.override(cfg, changes)
        vcfg = dataclasses.replace(vcfg, task=dataclasses.replace(vcfg.task,
                                                                  backend=physics_lib.resolve(vcfg.task.backend)))
        out.append(Value(i, label, changes, vcfg))
    if len(set(map(str, (config_lib.to_dict(v.config) for v in out)))) < len(out):
        raise config_lib.ConfigError(f"two {what} give the same config: {[v.label for v in out]}")
    return out


def values_from(cfg: config_lib.Config, variants: dict) -> list[Value]:
    """Named values, ``{label: {dotted field: value}}`` (a list of variants where a grid's product does not fit),
    typed as a grid's; the first is the reference."""
    if not variants:
        raise config_lib.ConfigError("a sweep needs a grid or at least one named value")
    typed = lambda changes: {f: vs[0][0] for f, vs in _typed(cfg, {f: [v] for f, v in changes.items()}).items()}  # noqa
    return _distinct(cfg, [(str(label), typed(changes) if changes else {}) for label, changes in variants.items()],
                     "named values")
