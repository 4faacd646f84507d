"""Policy-search strategies behind :class:`mjx_ballcup.types.Strategy`, one file each.

Each module defines a frozen ``Config`` dataclass (its settings, with a ``name``),
``make(config, num_dims, num_samples, *, group, log_basis) -> Strategy`` and ``Params``, the NamedTuple of its
traced numbers (the Config fields of the same names are numbers in the compiled program, not part of it).
Adding a strategy is one new file and one line in :data:`REGISTRY`; the compiled iteration, the checkpoints,
the metric files, the configuration and the command line know only the interface.
"""

from __future__ import annotations

from mjx_ballcup.strategies import cem, cmaes, enac, evosax_es, pibb, power, reinforce, rwr, snes

REGISTRY = {
    "power": power,
    "cem": cem,
    "cmaes": cmaes,
    "snes": snes,
    "pibb": pibb,
    "reinforce": reinforce,
    "enac": enac,
    "rwr": rwr,
    "evosax": evosax_es,  # any distribution-based evosax algorithm (name "evosax:SNES", or its algorithm field)
}


def module(name: str):
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; known: {', '.join(REGISTRY)}") from None


def config_class(name: str):
    """The ``Config`` dataclass of the strategy ``name``."""
    return module(name).Config


def config_of(name: str):
    """The default Config of ``name``; ``evosax:ALGORITHM`` is the evosax adapter with that algorithm."""
    base, sep, algorithm = name.partition(":")
    if sep and base != "evosax":
        raise ValueError(f"unknown strategy {name!r}: only evosax takes an algorithm after ':' (evosax:SNES)")
    return config_class(base)(algorithm=algorithm) if sep else config_class(base)()


def make(config, num_dims: int, num_samples: int, *, group=None, log_basis=None):
    """The strategy that ``config`` (one of the registered ``Config`` classes) describes."""
    return module(config.name).make(config, num_dims, num_samples, group=group, log_basis=log_basis)


def program_key(config) -> tuple:
    """What of ``config`` the compiled program depends on: its fields, with the traced ones (``Params``) replaced by
    a mark, and of ``sigma`` only which groups are searched. Two configs with the same key run one program."""
    import dataclasses

    traced = set(module(config.name).Params._fields)
    key = []
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if f.name == "sigma":
            v = tuple(x > 0 for x in v)
        elif f.name in traced:
            v = "traced"
        key.append((f.name, v))
    return (config.name, tuple(key))
