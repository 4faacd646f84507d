"""Best of K restarts: phase (b) run K times per learning seed, the run that catches most validation starts kept.

Policy search from one start policy ends in different local optima from seed to seed: runs of one recipe that catch
the same share of their training starts can differ by tens of points beyond them (results/double_noise_final: 55 to
96 % at twice the training noise). With ``phase_b.restarts`` K > 1 a learning seed's policy is the best of K runs by
its success on ``phase_b.restart_starts`` starts of :data:`mjx_ballcup.seeds.VALIDATION_SEED` at the training noise
(``phase_b.noise_scale``; under the task's perception and model), ties to the higher mean return, then to the lower
restart. Nothing above the training noise and no test start takes part in the choice.

Run k (0 .. K-1) of learning seed ``cfg.seed + j`` (j < S = ``cfg.seeds``) is learning seed ``cfg.seed + j + k * S``:
the K x S runs are one plain program of K x S seeds (:func:`program_config`), and a study's learning seeds ``seed ..
seed + K * S - 1`` share their keys with no other run. Restart 0 has the seed's own key: it is the seed's run without
restarts in a program of as many runs, bit for bit; against a program of S runs only up to float32 rounding (XLA
rounds a batch of K x S rows differently from one of S, and over a phase of contact dynamics that is another run).
The budget is K times the recipe's trials and K x ``restart_starts`` validation rollouts per seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import evaluation, phase_run, seeds


def program_config(cfg: config_lib.Config) -> config_lib.Config:
    """The program of ``cfg``'s restarts: ``cfg.seeds`` x K seeds from ``cfg.seed``, each a plain run (K = 1:
    ``cfg`` itself)."""
    k = cfg.phase_b.restarts
    if k == 1:
        return cfg
    return dataclasses.replace(cfg, seeds=cfg.seeds * k, phase_b=dataclasses.replace(cfg.phase_b, restarts=1))


def run_seeds(cfg: config_lib.Config) -> list[list[int]]:
    """The learning seeds of each seed's restarts: ``[[s, s + S, ...] for s in cfg's seeds]``."""
    s = cfg.seeds
    return [[cfg.seed + j + k * s for k in range(cfg.phase_b.restarts)] for j in range(s)]


def level(cfg: config_lib.Config) -> float:
    """The noise level the restarts are chosen at: the training noise (one scale; config refuses a mixture)."""
    return float(cfg.phase_b.noise_range[0])


def score(env, coupled, cfg: config_lib.Config, res: phase_run.PhaseResult) -> list[dict]:
    """Every run's final policy (``res``: the program of :func:`program_config`) on the validation starts that
    choose: :func:`mjx_ballcup.evaluation.success_by_level` rows, ``policy`` the run's index."""
    return evaluation.success_by_level(env, coupled, cfg.rollout, res.all_params, [level(cfg)],
                                       cfg.phase_b.restart_starts, seeds.VALIDATION_SEED, backend=cfg.task.backend,
                                       alpha=cfg.task.alpha, perception=cfg.perception_params(),
                                       model=cfg.model_params())


def choose(cfg: config_lib.Config, success, mean_return) -> list[int]:
    """The chosen run's index of each seed, from every run's validation success rate and mean return (indexed as
    the program's runs: run ``j + k * S`` is restart k of seed j)."""
    s, k = cfg.seeds, cfg.phase_b.restarts
    success, mean_return = np.asarray(success, float), np.asarray(mean_return, float)
    if success.shape != (s * k,) or mean_return.shape != (s * k,):
        raise ValueError(f"choose takes one success and one return per run ({s * k}), got {success.shape} and "
                         f"{mean_return.shape}")
    # the best success, then the best return, then the first restart (lexsort: the last key is the primary one)
    return [int(j + k_best * s) for j in range(s) for k_best in [np.lexsort((
        np.arange(k), -mean_return[j::s], -success[j::s]))[0]]]
