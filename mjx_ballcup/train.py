"""The compiled PoWER iteration, runs (lax.scan or a Python loop), seeds and sweeps, checkpoints.

One iteration (paper §III-B, DESIGN §4) is ONE jitted function:
  ask (S exploration samples of the learned groups) -> batched rollouts over S samples x P perturbed
  initial conditions (plus the current mean on the same conditions, for its success rate) -> returns
  (per sample, the mean over its P conditions, computed in log space) -> tell (importance buffer +
  return-weighted update).
The paper's protocol is S = P = 1 with importance sampling over the best K rollouts of the history;
the batched protocol uses hundreds of rollouts per iteration. A run is a ``lax.scan`` of the iteration
(:func:`run_scan`) or a Python loop over the same compiled step (:func:`run_loop`, with progress and
checkpoints); both give identical results for the same key, because iteration k always draws from
``fold_in(key, k)``. Seeds and numeric hyper-parameters are a ``vmap`` of :func:`run_scan`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, power
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib


@dataclasses.dataclass(frozen=True)
class LearnConfig:
    """Static sizes of a learning phase."""

    num_samples: int = 15  # S exploration samples per iteration
    num_conditions: int = 1  # P initial conditions per sample (perturbed when pos_std/vel_std > 0)
    buffer_size: int = 10  # K best rollouts of the history reused by importance sampling
    horizon: int = 200  # control steps (2 s at 100 Hz)
    chunk_size: int = 256  # per-device rollouts vmapped at once (see rollout.map_batch)
    reuse_history: bool = True  # importance sampling over the whole history (False: this iteration only)
    eval_conditions: int = 0  # E > 0: the mean policy runs on E fresh perturbed starts (0: on the P above)
    time_varying: bool = False  # PoWER's time-varying update: reward-to-go weighted by kernel activation
    adapt_variance: bool = False  # exploration std follows the return-weighted spread (power module doc)

    def __post_init__(self):
        for name in ("num_samples", "num_conditions", "buffer_size", "horizon", "chunk_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_conditions < 0:
            raise ValueError(f"eval_conditions must be >= 0, got {self.eval_conditions}")

    @property
    def rollouts_per_iteration(self) -> int:
        """Trials (exploration rollouts) per iteration; the mean policy's rollouts are not counted."""
        return self.num_samples * self.num_conditions

    @property
    def batch_size(self) -> int:
        """All rollouts of one iteration: the trials plus the mean policy's."""
        return self.rollouts_per_iteration + (self.eval_conditions or self.num_conditions)


class HyperParams(NamedTuple):
    """Traced numbers of a phase: a sweep over them is a vmap and never recompiles."""

    sigma: jax.Array  # (3,) exploration std for the groups w, kappa, delta (0 freezes a group)
    pos_std: jax.Array  # () std of the ball's initial x, y offset, m
    vel_std: jax.Array  # () std of the ball's initial x, y velocity, m/s
    alpha: jax.Array = jnp.float32(10000.0)  # () reward sharpness
    sigma_floor: jax.Array = jnp.float32(0.1)  # () with adapt_variance: lowest sigma, as a fraction of sigma


def hyper_params(sigma_w=1.0, sigma_kappa=0.0, sigma_delta=0.0, pos_std=0.0, vel_std=0.0, alpha=1e4,
                 sigma_floor=0.1):
    return HyperParams(sigma=jnp.array([sigma_w, sigma_kappa, sigma_delta], jnp.float32),
                       pos_std=jnp.float32(pos_std), vel_std=jnp.float32(vel_std), alpha=jnp.float32(alpha),
                       sigma_floor=jnp.float32(sigma_floor))


class LearnerState(NamedTuple):
    power: power.PowerState
    key: jax.Array  # () typed PRNG key of the run (iteration k uses fold_in(key, k))


class IterationMetrics(NamedTuple):
    mean_return: jax.Array  # () mean return of this iteration's exploration rollouts
    max_return: jax.Array  # ()
    success_rate: jax.Array  # () of the exploration rollouts
    mean_policy_return: jax.Array  # () the current mean parameters on the same initial conditions
    mean_policy_success: jax.Array  # () their success rate
    diverged: jax.Array  # () number of diverged rollouts
    all_zero: jax.Array  # () bool: no positive return in the buffer, theta did not move
    best_log_return: jax.Array  # () best log-return in the buffer
    sigma_scale: jax.Array  # () mean exploration std relative to the given one (1 without adapt_variance)


class Problem(NamedTuple):
    """Everything fixed during a phase: the primitive, the flat view of its weights, the rollout."""

    env: env_lib.BallCup
    coupled: coupling.CoupledConfig
    primitive: coupling.Primitive
    unravel: Callable
    group: np.ndarray  # (D,) group index per parameter (0 w, 1 kappa, 2 delta)
    rollout_fn: Callable
    log_basis: jax.Array  # (horizon, D) kernel activation per parameter, for the time-varying update


def make_problem(env, coupled: coupling.CoupledConfig, primitive: coupling.Primitive,
                 weights: coupling.CoupledWeights, config: LearnConfig):
    vec, unravel, group = coupling.flatten(weights)
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=config.horizon)
    ro = rollout_lib.make_rollout(env, coupling.make_policy(coupled), rcfg)
    log_basis = coupling.parameter_log_basis(coupled, primitive, config.horizon)
    return Problem(env, coupled, primitive, unravel, group, ro, log_basis), vec


def evaluate_fn(problem: Problem, sharding=None, chunk_size: int = 256):
    """(thetas (B, D), data0 (B, ...), alpha) -> TaskSignals (B,): one rollout per pair."""
    def single(theta, d, alpha):
        params = coupling.PolicyParams(problem.unravel(theta), problem.primitive)
        traj, _ = problem.rollout_fn(params, d)
        return rollout_lib.signals(problem.env, traj, alpha)

    def fn(thetas, data, alpha):
        alphas = jnp.broadcast_to(alpha, thetas.shape[:1])
        return rollout_lib.map_batch(single, thetas, data, alphas, sharding=sharding, chunk_size=chunk_size)

    return fn


def make_iteration(problem: Problem, config: LearnConfig, sharding=None):
    """Return ``iteration(state, hp) -> (state, IterationMetrics)``, pure; jit it (or scan it)."""
    pcfg = power.PowerConfig(num_dims=problem.group.size, num_samples=config.num_samples,
                             buffer_size=config.buffer_size, reuse_history=config.reuse_history,
                             adapt_variance=config.adapt_variance)
    evaluate = evaluate_fn(problem, sharding, config.chunk_size)
    s, p = config.num_samples, config.num_conditions
    group = jnp.asarray(problem.group)

    def iteration(state: LearnerState, hp: HyperParams):
        key = jax.random.fold_in(state.key, state.power.iteration)
        k_explore, k_init, k_eval = jax.random.split(key, 3)
        pparams = power.PowerParams(sigma=hp.sigma[group], sigma_floor=hp.sigma_floor)
        samples = power.ask(k_explore, pcfg, state.power, pparams)  # (S, D)
        task = env_lib.TaskParams(alpha=hp.alpha, pos_std=hp.pos_std, vel_std=hp.vel_std)
        starts = lambda k, n: jax.vmap(lambda kk: env_lib.reset(kk, problem.env, task))(jax.random.split(k, n))
        data = starts(k_init, p)
        th = jnp.repeat(samples, p, axis=0)  # S * P, sample-major
        dd = jax.tree.map(lambda a: jnp.tile(a, (s,) + (1,) * (a.ndim - 1)), data)
        e = config.eval_conditions or p
        de = starts(k_eval, e) if config.eval_conditions else data  # the mean policy's starts
        th = jnp.concatenate([th, jnp.broadcast_to(state.power.mean, (e,) + state.power.mean.shape)])
        dd = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), dd, de)
        sig = evaluate(th, dd, hp.alpha)
        mean_sig = jax.tree.map(lambda a: a[s * p:], sig)
        sig = jax.tree.map(lambda a: a[: s * p], sig)
        sample_log_ret = jax.nn.logsumexp(sig.log_ret.reshape(s, p), axis=1) - jnp.log(p)  # log mean over P
        log_q = None
        if config.time_varying:
            log_r = sig.log_rewards.reshape(s, p, -1)
            log_q = power.time_varying_log_q(log_r, problem.log_basis)
        new_power, pm = power.tell(pcfg, state.power, samples, sample_log_ret, log_q, pparams)
        metrics = IterationMetrics(
            mean_return=sig.ret.mean(), max_return=sig.ret.max(), success_rate=sig.success.mean(),
            mean_policy_return=mean_sig.ret.mean(), mean_policy_success=mean_sig.success.mean(),
            diverged=jnp.sum(sig.diverged) + jnp.sum(mean_sig.diverged), all_zero=pm.all_zero,
            best_log_return=pm.best_log_ret, sigma_scale=pm.mean_sigma_scale)
        new_state = LearnerState(power=new_power, key=state.key)
        if sharding is not None:  # the learner state stays replicated, so the step's signature is stable
            rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
            new_state, metrics = jax.lax.with_sharding_constraint((new_state, metrics), rep)
        return new_state, metrics

    return iteration, pcfg


def run_seeds(iteration, states: LearnerState, hp: HyperParams, num_iterations: int, *, sharding=None,
              batched_hp: bool = False):
    """Independent runs (seeds, and hyper-parameters when ``batched_hp``) as ONE program: a vmap of
    :func:`run_scan` over the leading axis of ``states`` (and ``hp``).

    With ``sharding`` (a :func:`mjx_ballcup.rollout.batch_sharding`) the runs are split over its devices
    with ``shard_map``, each device running its share as a vmap; the number of runs must divide evenly.
    Build ``iteration`` without a sharding of its own, and with a ``chunk_size`` such that runs per device
    x chunk_size stays within what one device vmaps well (see :func:`mjx_ballcup.rollout.map_batch`).
    """
    fn = jax.vmap(lambda st, h: run_scan(iteration, st, h, num_iterations), in_axes=(0, 0 if batched_hp else None))
    n = 1 if sharding is None else sharding.mesh.size
    if n == 1:
        return fn(states, hp)
    runs = jax.tree.leaves(states)[0].shape[0]
    if runs % n:
        raise ValueError(f"{runs} runs do not split over {n} devices")
    spec = jax.sharding.PartitionSpec(*sharding.mesh.axis_names)
    rep = jax.sharding.PartitionSpec()
    return jax.shard_map(fn, mesh=sharding.mesh, in_specs=(spec, spec if batched_hp else rep), out_specs=spec,
                         check_vma=False)(states, hp)


def init_learner(pcfg: power.PowerConfig, theta0, key) -> LearnerState:
    return LearnerState(power=power.init(pcfg, theta0), key=key)


def run_scan(iteration, state: LearnerState, hp: HyperParams, num_iterations: int):
    """A whole run as one lax.scan; returns (final state, metrics stacked over iterations)."""
    return jax.lax.scan(lambda st, _: iteration(st, hp), state, None, length=num_iterations)


# ---------------------------------------------------------------------------------------------- checkpoints


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, incompatible with the run, or unreadable."""


def _to_tree(state: LearnerState, metrics_so_far: dict) -> dict:
    return dict(power=state.power._asdict(), key=jax.random.key_data(state.key),
                metrics={k: np.asarray(v) for k, v in metrics_so_far.items()})


def save_checkpoint(directory: str, step: int, state: LearnerState, metrics_so_far: dict) -> None:
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=2)) as mgr:
        mgr.save(step, args=ocp.args.StandardSave(_to_tree(state, metrics_so_far)))
        mgr.wait_until_finished()


def load_checkpoint(directory: str, template: LearnerState, num_metrics_rows: int | None = None):
    """Restore the newest checkpoint in ``directory``; returns (step, state, metrics dict)."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint folder at {directory!r}: nothing to resume")
    try:
        mgr = ocp.CheckpointManager(directory)
        step = mgr.latest_step()
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"cannot read the checkpoints in {directory!r}: {exc}") from exc
    if step is None:
        raise CheckpointError(f"no checkpoint in {directory!r}: nothing to resume")
    try:
        raw = mgr.restore(step)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {step} in {directory!r} is corrupt or unreadable: {exc}") from exc
    finally:
        mgr.close()
    try:
        ptree = raw["power"]
        got = power.PowerState(**{k: jnp.asarray(ptree[k]) for k in power.PowerState._fields})
        for name, a, b in zip(power.PowerState._fields, got, template.power):
            if a.shape != b.shape or a.dtype != b.dtype:
                raise CheckpointError(f"checkpoint {step} in {directory!r} does not fit this run: {name} has "
                                      f"shape {a.shape} {a.dtype}, the run needs {b.shape} {b.dtype}")
        key = jax.random.wrap_key_data(jnp.asarray(raw["key"]))
        metrics = {k: np.asarray(v) for k, v in raw.get("metrics", {}).items()}
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {step} in {directory!r} lacks the learner state: {exc}") from exc
    if int(got.iteration) != step:
        raise CheckpointError(f"checkpoint {step} in {directory!r} holds iteration {int(got.iteration)}")
    return step, LearnerState(power=got, key=key), metrics


def run_loop(iteration_jit, state: LearnerState, hp: HyperParams, num_iterations: int, *,
             rollouts_per_iteration: int, checkpoint_dir: str | None = None, checkpoint_every: int = 0,
             resume: bool = False, log: Callable[[str], None] | None = print, max_iterations: int | None = None):
    """The same iterations as :func:`run_scan`, one compiled call each, with progress and checkpoints.

    ``max_iterations`` stops early after that many iterations of this call (to test interruption).
    Returns (final state, metrics dict of arrays over all iterations so far).
    """
    history: dict[str, list] = {f: [] for f in IterationMetrics._fields}
    start = 0
    if resume:
        if checkpoint_dir is None:
            raise CheckpointError("--resume needs a checkpoint folder")
        start, state, old = load_checkpoint(checkpoint_dir, state)
        for k in history:
            if k not in old or len(old[k]) != start:
                raise CheckpointError(f"checkpoint {start} in {checkpoint_dir!r} has no complete metric {k!r}")
            history[k] = list(old[k])
        if log:
            log(f"resumed from iteration {start} in {checkpoint_dir}")
    t_start = time.perf_counter()
    done = 0
    for it in range(start, num_iterations):
        if max_iterations is not None and done >= max_iterations:
            break
        t0 = time.perf_counter()
        state, m = iteration_jit(state, hp)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        done += 1
        for k, v in m._asdict().items():
            history[k].append(np.asarray(v))
        if log:
            left = (time.perf_counter() - t_start) / done * (num_iterations - it - 1)
            warn = "  [all returns zero: theta unchanged]" if bool(m.all_zero) else ""
            log(f"iter {it + 1:4d}/{num_iterations}: return mean {float(m.mean_return):.3g} max "
                f"{float(m.max_return):.3g}, success {100 * float(m.success_rate):5.1f} % (mean policy "
                f"{100 * float(m.mean_policy_success):5.1f} %), {rollouts_per_iteration / dt:7.1f} rollouts/s, "
                f"{left:6.0f} s left{warn}")
        if checkpoint_dir and checkpoint_every and ((it + 1) % checkpoint_every == 0 or it + 1 == num_iterations):
            save_checkpoint(checkpoint_dir, it + 1, state, {k: np.stack(v) for k, v in history.items()})
    return state, {k: np.stack(v) if v else np.zeros((0,)) for k, v in history.items()}
