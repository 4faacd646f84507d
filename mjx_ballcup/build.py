"""The pieces of the paper's pipeline built from a :class:`mjx_ballcup.config.Config`: the task, the coupled
primitive's structure, imitation, the closed-loop rollout of a policy, ybar refitted to a rollout, the coupling
variants (none / PD / learned), and the learning problem with its strategy, sizes and PRNG keys.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import coupling, dmp, imitation, perception, strategies, train, uncertainty
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup import rollout as rollout_lib


def coupled_config(cfg: config_lib.Config) -> coupling.CoupledConfig:
    p = cfg.primitive
    return coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=p.num_kernels),
                                  num_coupling_kernels=p.num_coupling_kernels, control_dt=cfg.rollout.control_dt)



def check_fits(cfg: config_lib.Config, memory_bytes: int | None = None) -> None:
    """Refuse, before any work, sizes whose arrays cannot fit in this machine's memory (``memory_bytes``, default
    its physical memory): per phase iteration the strategy's samples (seeds x samples x parameters) and the
    rollouts' per-step signals (seeds x samples x conditions x horizon), and the evaluation's starts per level
    (evaluation.num). The estimate errs low (what the program holds at least), so it refuses only the impossible,
    with a :class:`mjx_ballcup.config.ConfigError` naming the flags."""
    import os

    total = memory_bytes or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    c = coupled_config(cfg)  # the parameters from the primitive's own sizes: w (N, K), kappa and delta (M, K, dy)
    dim = c.dmp.num_kernels * c.dmp.num_dofs + 2 * c.num_coupling_kernels * c.dmp.num_dofs * c.external_dims
    gib = lambda b: f"{b / 2**30:.3g} GiB"  # noqa: E731
    for phase in ("phase_a", "phase_b"):
        ph = getattr(cfg, phase)
        need = cfg.seeds * ph.samples * (4 * dim + 16 * ph.conditions * cfg.rollout.horizon)
        if need > total // 2:
            flag = "--" + phase.replace("_", "-")
            raise config_lib.ConfigError(
                f"{flag}.samples x {flag}.conditions x --seeds ({cfg.seeds} x {ph.samples} x {ph.conditions}) needs "
                f"at least {gib(need)} per iteration, more than half of this machine's {gib(total)}")
    check_evaluation_fits(cfg.evaluation.num, "--evaluation.num", total)


def check_evaluation_fits(num: int, flag: str = "--num", memory_bytes: int | None = None) -> None:
    """Refuse ``num`` held-out starts per level whose states and results cannot fit in half of this machine's memory
    (``memory_bytes``, default its physical memory), a :class:`mjx_ballcup.config.ConfigError` naming ``flag``."""
    import os

    total = memory_bytes or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    need = 256 * num  # a start's state and its results, per level
    if need > total // 2:
        raise config_lib.ConfigError(f"{flag} {num} needs at least {need / 2**30:.3g} GiB per level, more than half "
                                     f"of this machine's {total / 2**30:.3g} GiB")



def load_env(cfg: config_lib.Config) -> env_lib.BallCup:
    return env_lib.load(cfg.task.xml)



def imitate(coupled: coupling.CoupledConfig, demo: demo_lib.DemoData):
    """Bootstrapped imitation of the demonstration (gbar on ball - cup first, then the cup primitive),
    over the whole recording (movement and catch), so the primitive's phase spans the episode."""
    return imitation.fit_coupled(coupled, demo.time, demo.cup, demo.ball)



def refit_ybar(coupled: coupling.CoupledConfig, primitive: coupling.Primitive, traj: env_lib.Trajectory,
               duration: float | None = None) -> coupling.Primitive:
    """The expected course of y from a (successful) rollout: gbar fitted to its ball - cup path."""
    t = np.asarray(traj.time, np.float64)
    y = np.asarray(traj.ball_pos, np.float64) - np.asarray(traj.cup_pos, np.float64)
    if duration is not None:
        keep = t <= duration + 1e-9
        t, y = t[keep], y[keep]
    cfg = dataclasses.replace(coupled.dmp, num_dofs=coupled.external_dims)
    ybar = imitation.fit(cfg, [(t, y)], control_dt=coupled.control_dt)
    return primitive._replace(ybar=ybar._replace(tau=primitive.cup.tau))



def hand_gains(cfg: config_lib.Config) -> dict:
    return dict(kp=cfg.primitive.hand_kp, kd=cfg.primitive.hand_kd, t_on=cfg.primitive.hand_t_on)



def tuned_pd_gains() -> dict:
    """The tuned PD coupling's gains (config.TUNED_PD) as coupling.hand_tuned takes them."""
    g = config_lib.TUNED_PD
    return dict(kp=g["hand_kp"], kd=g["hand_kd"], t_on=g["hand_t_on"])


def coupling_variant(coupled, primitive, weights: coupling.CoupledWeights, which: str, **gains):
    """The same w with no coupling ('none'), the PD coupling ('hand', gains as given), the tuned PD ('tuned_pd',
    config.TUNED_PD's gains), the first-guess PD ('first_guess_pd', the config defaults kp 20, kd 4), or as given
    ('learned')."""
    if which == "none":
        return coupling.zero_coupling(coupled, weights.w)
    if which == "hand":
        return coupling.hand_tuned(coupled, primitive, weights.w, **gains)
    if which == "tuned_pd":
        return coupling.hand_tuned(coupled, primitive, weights.w, **tuned_pd_gains())
    if which == "first_guess_pd":
        return coupling.hand_tuned(coupled, primitive, weights.w, **hand_gains(config_lib.Config()))
    if which == "learned":
        return weights
    raise ValueError(f"coupling must be one of {config_lib.COUPLINGS}, got {which!r}")



def phase_b_start(env, cfg: config_lib.Config, coupled: coupling.CoupledConfig, params_a: coupling.PolicyParams,
                  log=print) -> tuple[coupling.CoupledWeights, coupling.Primitive]:
    """Where phase (b) starts from phase (a)'s policy: ybar refitted to its nominal rollout, and the coupling of
    ``cfg.primitive.coupling_init`` (the PD coupling's gains, or none) on its w: (weights, primitive)."""
    traj, sig = nominal_rollout(env, coupled, params_a, cfg.rollout, backend=cfg.task.backend)
    if not bool(sig.success):
        log("warning: phase (a)'s policy does not catch the ball on the nominal start; ybar is fitted to a "
            "failed trajectory")
    prim = refit_ybar(coupled, params_a.primitive, traj)
    which = {"hand": "hand", "zero": "none"}[cfg.primitive.coupling_init]
    weights = coupling_variant(coupled, prim, params_a.weights, which, **hand_gains(cfg))
    return weights, prim


def evaluation_variants(cfg: config_lib.Config, coupled: coupling.CoupledConfig, weights_a: coupling.CoupledWeights,
                        params_b: coupling.PolicyParams, couplings) -> dict:
    """{coupling: PolicyParams} of the held-out evaluation: 'none', 'hand' (the PD coupling of ``cfg``) and
    'tuned_pd' on phase (a)'s w, 'learned' the phase (b) policy itself; all with phase (b)'s primitive (its ybar)."""
    out = {}
    for c in couplings:
        w = params_b.weights if c == "learned" else coupling_variant(coupled, params_b.primitive, weights_a, c,
                                                                      **hand_gains(cfg))
        out[c] = coupling.PolicyParams(w, params_b.primitive)
    return out


class Start(NamedTuple):
    """A rollout's start where the task is perceived or its model uncertain: the physics data, the rollout's camera
    (``()`` where not perceived) and its drawn model (``()`` where nominal)."""

    data: object
    camera: object = ()
    model: object = ()


def policy_rollout(env, coupled, rollout_cfg: rollout_lib.RolloutConfig, backend: str = physics_lib.DEFAULT, *,
                   record_qpos: bool = False, perceived: bool = False, uncertain: bool = False):
    """The closed-loop rollout of the coupled primitive: (PolicyParams, start) -> (Trajectory, final data). The
    start (:func:`start`) is the physics data, or a :class:`Start` where the task is ``perceived`` (the ball seen
    through the camera and the tracker) or its model ``uncertain`` (each rollout on its drawn model)."""
    policy = coupling.make_policy(coupled, env_lib.external_variable)
    if perceived:
        policy = env_lib.perceived(policy, rollout_cfg.control_dt)
    ro = env_lib.make_rollout(env, policy, rollout_cfg, backend=backend, record_qpos=record_qpos)
    if not (perceived or uncertain):
        return ro

    def rollout(params, start: Start, *args):
        model = start.model if uncertain else None
        traj, d = ro(perception.Sensed(params, start.camera) if perceived else params, start.data, *args, model=model)
        return env_lib.with_cup_radius(traj, model), d

    return rollout


def start(env, key, task: env_lib.TaskParams, perceived: bool = False, uncertain: bool = False):
    """The start a rollout runs from, drawn by ``key``: the physics data (env.reset); a :class:`Start` with the
    rollout's camera where the task is perceived and its drawn model where it is uncertain (the ball then hangs at
    the drawn string's rest length)."""
    if not uncertain:
        data = env_lib.reset(key, env, task)
        return Start(data, perception.camera(key, task.perception)) if perceived else data
    model = uncertainty.draw(key, task.model, uncertainty.nominal(env))
    data = env_lib.reset(key, env, task, string_change=model.string_length - env.geometry.string_length)
    return Start(data, perception.camera(key, task.perception) if perceived else (), model)


def single_rollout(env, coupled, rollout_cfg=rollout_lib.RolloutConfig(), backend=physics_lib.DEFAULT):
    """One jitted single rollout (recording qpos, for rendering) per (task, primitive structure, rollout config,
    physics): compiled once, reused (the nominal rollouts, Fig. 5 and the video share it)."""
    return _single_rollout(env, coupled, rollout_cfg, physics_lib.resolve(backend))



@functools.lru_cache(maxsize=8)
def _single_rollout(env, coupled, rollout_cfg, backend):
    return jax.jit(policy_rollout(env, coupled, rollout_cfg, backend, record_qpos=True))



def nominal_rollout(env, coupled, params, rollout_cfg=rollout_lib.RolloutConfig(), data0=None,
                    backend=physics_lib.DEFAULT):
    """One rollout of ``params`` from the nominal start (or ``data0``); returns (Trajectory, TaskSignals)."""
    traj, _ = single_rollout(env, coupled, rollout_cfg, backend)(params, env.mjx_data0 if data0 is None else data0)
    return traj, env_lib.signals(env, traj)



_SPREAD_TAG = 0x73707264  # "sprd": a start's share of its phase's top noise scale, folded into the start's key


def noise_low(phase: config_lib.PhaseConfig) -> float:
    """The smallest share of ``phase``'s top noise scale a start draws: LOW / HIGH of its range (1: one scale)."""
    lo, hi = phase.noise_range
    return lo / hi if hi > 0 else 1.0


def spread_noise(task: env_lib.TaskParams, key, low: float) -> env_lib.TaskParams:
    """``task`` (at a phase's top noise scale) with its start stds times a share drawn uniformly in [``low``, 1]
    from ``key``: a phase whose noise_scale is a range (LOW, HIGH) draws each start's scale uniformly between them.
    The share is folded into the key, so a start's offsets are the ones the top scale draws, times its share."""
    f = low + (1.0 - low) * jax.random.uniform(jax.random.fold_in(key, _SPREAD_TAG))
    return task._replace(pos_std=task.pos_std * f, vel_std=task.vel_std * f)


def make_problem(env, coupled: coupling.CoupledConfig, primitive: coupling.Primitive,
                 weights: coupling.CoupledWeights, rollout_cfg: rollout_lib.RolloutConfig,
                 backend: str = physics_lib.DEFAULT, perceived: bool = False, uncertain: bool = False,
                 noise_low: float = 1.0):
    """The learning problem over the flat vector of ``weights``: (train.Problem, theta0 (D,), unravel). With
    ``noise_low`` < 1 each start's noise is drawn between that share of the task's and the task's
    (:func:`spread_noise`; static: the programs of one noise scale are those of a task without it)."""
    vec, unravel, group = coupling.flatten(weights)
    ro = policy_rollout(env, coupled, rollout_cfg, backend, perceived=perceived, uncertain=uncertain)
    spread = (lambda task, key: task) if noise_low >= 1 else (lambda task, key: spread_noise(task, key, noise_low))
    problem = train.Problem(
        reset=lambda key, task: start(env, key, spread(task, key), perceived, uncertain),
        rollout=lambda theta, d: ro(coupling.PolicyParams(unravel(theta), primitive), d),
        signals=lambda traj, task: env_lib.signals(env, traj, task.alpha),
        group=group, log_basis=coupling.parameter_log_basis(coupled, primitive, rollout_cfg.horizon))
    return problem, vec, unravel



def sizes(phase: config_lib.PhaseConfig) -> train.IterationSizes:
    return train.IterationSizes(num_samples=phase.samples, num_conditions=phase.conditions,
                                eval_conditions=phase.eval_conditions, chunk_size=phase.chunk_size,
                                common_starts=phase.common_starts)



def make_strategy(phase: config_lib.PhaseConfig, problem: train.Problem, num_dims: int):
    return strategies.make(phase.strategy, num_dims, phase.samples, group=problem.group, log_basis=problem.log_basis)



def hyper_params(strategy, phase: config_lib.PhaseConfig, alpha: float, perception_params=None,
                 model_params=None) -> train.HyperParams:
    return train.HyperParams(strategy=strategy.default_params(),
                             task=env_lib.noise(phase.noise_range[1], alpha, perception_params, model_params))



def phase_key(seed: int, name: str, tag: int | None = None) -> jax.Array:
    """The PRNG key of phase ``name`` of seed ``seed`` (``tag`` replaces the phase's default tag ord(name))."""
    return jax.random.fold_in(jax.random.key(seed), ord(name) if tag is None else tag)

