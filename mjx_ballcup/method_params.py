"""The policy-search methods' settings on this task, kept beside it (as mujoco_playground's ``config/*_params.py``):
per protocol each method's fixed settings and the hyper-parameter a comparison searches (``selection.Candidate``:
dotted config fields; a number for ``strategy.sigma`` scales the protocol's exploration std), and the values that
validation chose (:data:`TUNED`; ``tests/test_method_params.py`` ties them to the committed tables).

Protocols (phase (b) from the shipped phase-(a) policy ``reproduce_a_hand`` with the tuned PD coupling, w frozen, the
main job's exploration std (0, 300, 15) and training noise, every method the same trials):

- ``batched``: 10 iterations x 24 samples x 4 starts (960 trials); PoWER over each iteration's best 10;
- ``few``: 120 iterations x 8 samples x 1 start (the same 960 trials); PoWER with importance sampling over the
  best 10 of the history (8 rollouts are too few alone); CEM's elite the best quarter;
- ``a``: phase (a) from the imitation of the clear miss (``demonstration_far``), the nominal start, 8 rollouts per
  iteration for 30 iterations, w searched (sigma_w 5), the coupling off; RWR on ranks (the nominal returns underflow
  before the first catch).

Each grid is centred on a pilot's choice with a factor of 2 (4 for RWR's beta) either side; a choice at an edge is
extended beyond it (:func:`mjx_ballcup.selection.tune_and_test`).
"""

from __future__ import annotations

from mjx_ballcup import config as config_lib
from mjx_ballcup.selection import Candidate

START = "reproduce_a_hand"  # the shipped phase-(a) policy every phase-(b) protocol starts from
METHODS = ("power", "cem", "cmaes", "snes", "pibb", "reinforce", "enac", "rwr")
SIZES = {"batched": {"phase_b.iterations": 10, "phase_b.samples": 24, "phase_b.conditions": 4},
         "few": {"phase_b.iterations": 120, "phase_b.samples": 8, "phase_b.conditions": 1},
         "a": {"task.demonstration": "demonstration_far", "phase_a.iterations": 30, "phase_a.samples": 8}}
_HP = {"sigma": "strategy.sigma", "learning_rate": "strategy.learning_rate", "beta": "strategy.beta"}

# protocol -> method -> (fixed settings of its strategy, the searched setting, its grid)
_TABLES = {
    "batched": {
        "power": (dict(buffer_size=10, reuse_history=False), "sigma", (0.5, 1.0, 2.0)),
        "cem": (dict(elite_fraction=0.1), "sigma", (0.25, 0.5, 1.0)),
        "cmaes": ({}, "sigma", (0.5, 1.0, 2.0)),
        "snes": ({}, "sigma", (0.25, 0.5, 1.0)),
        "pibb": (dict(eliteness=10.0), "sigma", (0.25, 0.5, 1.0)),
        "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.01, 0.03, 0.1)),
        "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.01, 0.03, 0.1)),
        # its std x0.25, fixed (beta searched): chosen on validation over x0.25 ... x2 (results/strategies_std/)
        "rwr": (dict(utility="return", sigma=0.25), "beta", (20.0, 80.0, 320.0)),
    },
    "few": {
        "power": (dict(buffer_size=10, reuse_history=True), "sigma", (0.5, 1.0, 2.0)),
        "cem": (dict(elite_fraction=0.25), "sigma", (0.25, 0.5, 1.0)),
        "cmaes": ({}, "sigma", (0.5, 1.0, 2.0)),
        "snes": ({}, "sigma", (0.5, 1.0, 2.0)),
        "pibb": (dict(eliteness=10.0), "sigma", (0.25, 0.5, 1.0)),
        "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.01, 0.03, 0.1)),
        "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.01, 0.03, 0.1)),
        # its std x0.0625, fixed (beta searched): chosen on validation over x1 ... x0.0078125 and the EM std refit
        "rwr": (dict(utility="return", sigma=0.0625), "beta", (320.0, 1280.0, 5120.0)),
    },
    "a": {
        "power": (dict(buffer_size=10, reuse_history=True), "sigma", (0.5, 1.0, 2.0)),
        "cem": (dict(elite_fraction=0.25), "sigma", (0.5, 1.0, 2.0)),
        "cmaes": ({}, "sigma", (0.5, 1.0, 2.0)),
        "snes": ({}, "sigma", (0.5, 1.0, 2.0)),
        "pibb": (dict(eliteness=10.0), "sigma", (0.5, 1.0, 2.0)),
        "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.03, 0.1, 0.3)),
        "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.03, 0.1, 0.3)),
        "rwr": (dict(utility="rank"), "beta", (5.0, 20.0, 80.0)),
    },
}
# the values validation chose (results/strategies_batched/choice.json, results/strategies_few/choice.json,
# results/strategies_a/choice.json; PoWER's and CMA-ES's few-protocol std still at an edge: their smallest tried)
TUNED = {
    "batched": dict(power=0.25, cem=0.5, cmaes=0.5, snes=0.5, pibb=0.25, reinforce=0.03, enac=0.03, rwr=1280.0),
    "few": dict(power=0.03125, cem=0.125, cmaes=0.03125, snes=0.125, pibb=0.125, reinforce=0.1, enac=0.1, rwr=1280.0),
    "a": dict(power=4.0, cem=8.0, cmaes=2.0, snes=2.0, pibb=4.0, reinforce=1.0, enac=1.0, rwr=80.0),
}


def _phase(protocol: str) -> str:
    return "phase_a" if protocol == "a" else "phase_b"


def _known(protocol: str, method: str | None = None) -> None:
    if protocol not in _TABLES:
        raise config_lib.ConfigError(f"unknown protocol {protocol!r}; known: {', '.join(_TABLES)}")
    if method is not None and method not in _TABLES[protocol]:
        raise config_lib.ConfigError(f"unknown method {method!r}; known: {', '.join(METHODS)}")


def candidate(protocol: str, method: str) -> Candidate:
    """``method``'s fixed settings and searched setting in ``protocol``, as dotted config fields."""
    _known(protocol, method)
    fixed, hp, grid = _TABLES[protocol][method]
    ph = _phase(protocol)
    return Candidate({f"{ph}.strategy.name": method} | {f"{ph}.strategy.{k}": v for k, v in fixed.items()},
                     f"{ph}.{_HP[hp]}", grid)


def candidates(protocol: str, methods=METHODS) -> dict:
    return {m: candidate(protocol, m) for m in methods}


def base_config(protocol: str) -> config_lib.Config:
    """The default configuration with ``protocol``'s sizes (phase (b) protocols: every phase-(b) sample evaluated
    on the training starts only, no extra monitoring rollouts beyond the default's)."""
    _known(protocol)
    return config_lib.override(config_lib.default_config(), SIZES[protocol])


def tuned_config(method: str, protocol: str = "batched") -> config_lib.Config:
    """``protocol``'s configuration with ``method`` at the value validation chose (:data:`TUNED`)."""
    from mjx_ballcup import study_values  # typed as a study's values: a number for sigma scales the protocol's

    c = candidate(protocol, method)
    return study_values.values_from(base_config(protocol), {method: c.changes | {c.field: TUNED[protocol][method]}}
                                    )[0].config
