"""Policy-search strategies behind :class:`mjx_ballcup.types.Strategy`, one file each.

Each module defines a frozen ``Config`` dataclass (its settings, with a ``name``) and
``make(config, num_dims, num_samples, *, group, log_basis) -> Strategy``. Adding a strategy is one new file
and one line in :data:`REGISTRY`; the compiled iteration, the checkpoints, the metric files, the
configuration and the command line know only the interface.
"""

from __future__ import annotations

from mjx_ballcup.strategies import cem, power

REGISTRY = {
    "power": power,
    "cem": cem,
}


def module(name: str):
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; known: {', '.join(REGISTRY)}") from None


def config_class(name: str):
    """The ``Config`` dataclass of the strategy ``name``."""
    return module(name).Config


def make(config, num_dims: int, num_samples: int, *, group=None, log_basis=None):
    """The strategy that ``config`` (one of the registered ``Config`` classes) describes."""
    return module(config.name).make(config, num_dims, num_samples, group=group, log_basis=log_basis)
