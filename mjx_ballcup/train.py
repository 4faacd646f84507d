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
from typing import Callable, NamedTuple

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

    def __post_init__(self):
        for name in ("num_samples", "num_conditions", "buffer_size", "horizon", "chunk_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def rollouts_per_iteration(self) -> int:
        return self.num_samples * self.num_conditions


class HyperParams(NamedTuple):
    """Traced numbers of a phase: a sweep over them is a vmap and never recompiles."""

    sigma: jax.Array  # (3,) exploration std for the groups w, kappa, delta (0 freezes a group)
    pos_std: jax.Array  # () std of the ball's initial x, y offset, m
    vel_std: jax.Array  # () std of the ball's initial x, y velocity, m/s
    alpha: jax.Array = jnp.float32(10000.0)  # () reward sharpness


def hyper_params(sigma_w=1.0, sigma_kappa=0.0, sigma_delta=0.0, pos_std=0.0, vel_std=0.0, alpha=1e4):
    return HyperParams(sigma=jnp.array([sigma_w, sigma_kappa, sigma_delta], jnp.float32),
                       pos_std=jnp.float32(pos_std), vel_std=jnp.float32(vel_std), alpha=jnp.float32(alpha))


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


class Problem(NamedTuple):
    """Everything fixed during a phase: the primitive, the flat view of its weights, the rollout."""

    env: env_lib.BallCup
    coupled: coupling.CoupledConfig
    primitive: coupling.Primitive
    unravel: Callable
    group: np.ndarray  # (D,) group index per parameter (0 w, 1 kappa, 2 delta)
    rollout_fn: Callable


def make_problem(env, coupled: coupling.CoupledConfig, primitive: coupling.Primitive,
                 weights: coupling.CoupledWeights, config: LearnConfig):
    vec, unravel, group = coupling.flatten(weights)
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=config.horizon)
    ro = rollout_lib.make_rollout(env, coupling.make_policy(coupled), rcfg)
    return Problem(env, coupled, primitive, unravel, group, ro), vec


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
                             buffer_size=config.buffer_size, reuse_history=config.reuse_history)
    evaluate = evaluate_fn(problem, sharding, config.chunk_size)
    s, p = config.num_samples, config.num_conditions
    group = jnp.asarray(problem.group)

    def iteration(state: LearnerState, hp: HyperParams):
        key = jax.random.fold_in(state.key, state.power.iteration)
        k_explore, k_init = jax.random.split(key)
        sigma = hp.sigma[group]
        samples = power.ask(k_explore, pcfg, state.power, power.PowerParams(sigma=sigma))  # (S, D)
        task = env_lib.TaskParams(alpha=hp.alpha, pos_std=hp.pos_std, vel_std=hp.vel_std)
        data = jax.vmap(lambda k: env_lib.reset(k, problem.env, task))(jax.random.split(k_init, p))
        thetas = jnp.concatenate([samples, state.power.mean[None]])  # (S + 1, D)
        th = jnp.repeat(thetas, p, axis=0)  # (S + 1) * P, sample-major
        dd = jax.tree.map(lambda a: jnp.tile(a, (s + 1,) + (1,) * (a.ndim - 1)), data)
        sig = evaluate(th, dd, hp.alpha)
        log_ret = sig.log_ret.reshape(s + 1, p)
        sample_log_ret = jax.nn.logsumexp(log_ret[:s], axis=1) - jnp.log(p)  # log of the mean over P
        new_power, pm = power.tell(pcfg, state.power, samples, sample_log_ret)
        ret = sig.ret.reshape(s + 1, p)
        succ = sig.success.reshape(s + 1, p)
        metrics = IterationMetrics(
            mean_return=ret[:s].mean(), max_return=ret[:s].max(), success_rate=succ[:s].mean(),
            mean_policy_return=ret[s].mean(), mean_policy_success=succ[s].mean(),
            diverged=jnp.sum(sig.diverged), all_zero=pm.all_zero, best_log_return=pm.best_log_ret)
        new_state = LearnerState(power=new_power, key=state.key)
        if sharding is not None:  # the learner state stays replicated, so the step's signature is stable
            rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
            new_state, metrics = jax.lax.with_sharding_constraint((new_state, metrics), rep)
        return new_state, metrics

    return iteration, pcfg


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
