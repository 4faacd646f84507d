"""The compiled iteration of a policy-search strategy, runs (lax.scan or a Python loop), seeds, checkpoints.

One iteration (paper §III-B, DESIGN §4) is ONE jitted function:
  ask (S samples of the strategy) -> batched rollouts over S samples x P perturbed initial conditions
  (plus the strategy's mean on the same conditions or on E fresh ones, for its success rate) -> returns (per
  sample, the mean over its P conditions, computed in log space) -> tell.
It knows the strategy only through :class:`mjx_ballcup.types.Strategy` and the task only through a
:class:`Problem` (reset, rollout, signals). The paper's protocol is S = P = 1 with importance sampling over
the best K rollouts of the history; the batched protocol uses hundreds of rollouts per iteration. A run is a
``lax.scan`` of the iteration (:func:`run_scan`) or a Python loop over the same compiled step
(:func:`run_loop`, with progress and checkpoints); both give identical results for the same key, because
iteration k always draws from ``fold_in(key, k)``. Seeds and numeric hyper-parameters are a ``vmap`` of
:func:`run_scan` (:func:`run_seeds`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import distributed
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.types import Evaluation, Strategy


@dataclasses.dataclass(frozen=True)
class IterationSizes:
    """Static sizes of one iteration (hashable; a change recompiles)."""

    num_samples: int  # S strategy samples per iteration
    num_conditions: int = 1  # P initial conditions per sample (perturbed when the task's stds are > 0)
    eval_conditions: int = 0  # E > 0: the mean runs on E fresh perturbed starts (0: on the P above)
    chunk_size: int = 256  # per-device rollouts vmapped at once (see rollout.map_batch)
    common_starts: bool = True  # every sample of an iteration runs on the same P starts (common random numbers)

    def __post_init__(self):
        for name in ("num_samples", "num_conditions", "chunk_size"):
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

    strategy: Any  # the strategy's params pytree (e.g. PowerParams: sigma per group, ...)
    task: Any  # the task's params (for Ball-in-a-Cup env.TaskParams: alpha, pos_std, vel_std)


class LearnerState(NamedTuple):
    strategy: Any  # the strategy's state pytree
    key: jax.Array  # () typed PRNG key of the run (iteration k uses fold_in(key, k))
    iteration: jax.Array  # () int32, iterations done


def _count(sig, field: str) -> jax.Array:
    """How many rollouts carry a flag (0 for a task whose signals lack it)."""
    flag = getattr(sig, field, None)
    return jnp.zeros((), jnp.int32) if flag is None else jnp.sum(flag)


class IterationMetrics(NamedTuple):
    mean_return: jax.Array  # () mean return of this iteration's exploration rollouts
    max_return: jax.Array  # ()
    success_rate: jax.Array  # () of the exploration rollouts
    mean_policy_return: jax.Array  # () the strategy's mean on its starts
    mean_policy_success: jax.Array  # () its success rate
    mean_policy_log_return: jax.Array  # () log of mean_policy_return, from the log-returns (a miss's return
    #   underflows to 0 in float32, its log-return does not: it still orders policies that all miss)
    diverged: jax.Array  # () number of diverged rollouts (absurd ones included)
    absurd: jax.Array  # () number of absurd rollouts (targets out of reach or torques saturated; env.TaskSignals)
    strategy: Any  # the strategy's metrics NamedTuple (e.g. PowerMetrics)


def flat_metrics(m: IterationMetrics) -> dict:
    """One flat dict of named metrics (the task's, then the strategy's), as written to metrics.csv."""
    out = {k: v for k, v in m._asdict().items() if k != "strategy"}
    for k, v in m.strategy._asdict().items():
        if k in out:
            raise ValueError(f"strategy metric {k!r} collides with a task metric")
        out[k] = v
    return out


class Problem(NamedTuple):
    """Everything fixed during a phase, as functions of one instance (the task is behind them)."""

    reset: Callable  # (key, task_params) -> a start (the initial physics data, with the rollout's camera if any)
    rollout: Callable  # (theta (D,), start) -> (trajectory, final data)
    signals: Callable  # (trajectory, task_params) -> task signals (ret, log_ret, log_rewards, success, diverged)
    group: np.ndarray  # (D,) group index per parameter
    log_basis: jax.Array  # (horizon, D) kernel activation per parameter, for the time-varying update


def evaluate_fn(problem: Problem, sharding=None, chunk_size: int = 256):
    """(thetas (B, D), data0 (B, ...), task params) -> task signals (B,): one rollout per pair."""
    def single(theta, d, task):
        traj, _ = problem.rollout(theta, d)
        return problem.signals(traj, task)

    def fn(thetas, data, task):
        tasks = jax.tree.map(lambda a: jnp.broadcast_to(a, thetas.shape[:1]), task)
        return rollout_lib.map_batch(single, thetas, data, tasks, sharding=sharding, chunk_size=chunk_size)

    return fn


def make_iteration(problem: Problem, sizes: IterationSizes, strategy: Strategy, sharding=None):
    """Return ``iteration(state, hp) -> (state, IterationMetrics)``, pure; jit it (or scan it)."""
    if strategy.num_samples != sizes.num_samples:
        raise ValueError(f"the strategy makes {strategy.num_samples} samples, the iteration runs {sizes.num_samples}")
    evaluate = evaluate_fn(problem, sharding, sizes.chunk_size)
    s, p = sizes.num_samples, sizes.num_conditions

    def iteration(state: LearnerState, hp: HyperParams):
        key = jax.random.fold_in(state.key, state.iteration)
        k_explore, k_init, k_eval = jax.random.split(key, 3)
        samples, sstate = strategy.ask(k_explore, state.strategy, hp.strategy)  # (S, D)
        starts = lambda k, n: jax.vmap(lambda kk: problem.reset(kk, hp.task))(jax.random.split(k, n))
        th = jnp.repeat(samples, p, axis=0)  # S * P, sample-major: rows i*P .. i*P+P-1 are sample i
        if sizes.common_starts:  # start j at row i*P + j for every sample i
            data = starts(k_init, p)
            dd = jax.tree.map(lambda a: jnp.tile(a, (s,) + (1,) * (a.ndim - 1)), data)
        else:  # S * P independent starts; the mean runs on the first sample's
            dd = starts(k_init, s * p)
            data = jax.tree.map(lambda a: a[:p], dd)
        e = sizes.eval_conditions or p
        de = starts(k_eval, e) if sizes.eval_conditions else data  # the mean's starts
        mean = strategy.mean(state.strategy)
        th = jnp.concatenate([th, jnp.broadcast_to(mean, (e,) + mean.shape)])
        dd = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), dd, de)
        sig = evaluate(th, dd, hp.task)
        mean_sig = jax.tree.map(lambda a: a[s * p:], sig)
        sig = jax.tree.map(lambda a: a[: s * p], sig)
        sample_log_ret = jax.nn.logsumexp(sig.log_ret.reshape(s, p), axis=1) - jnp.log(p)  # log mean over P
        evaluation = Evaluation(log_ret=sample_log_ret, log_rewards=sig.log_rewards.reshape(s, p, -1))
        new_sstate, sm = strategy.tell(sstate, samples, evaluation, hp.strategy)
        metrics = IterationMetrics(
            mean_return=sig.ret.mean(), max_return=sig.ret.max(), success_rate=sig.success.mean(),
            mean_policy_return=mean_sig.ret.mean(), mean_policy_success=mean_sig.success.mean(),
            mean_policy_log_return=jax.nn.logsumexp(mean_sig.log_ret) - jnp.log(e),
            diverged=jnp.sum(sig.diverged) + jnp.sum(mean_sig.diverged),
            absurd=_count(sig, "absurd") + _count(mean_sig, "absurd"), strategy=sm)
        new_state = LearnerState(strategy=new_sstate, key=state.key, iteration=state.iteration + 1)
        if sharding is not None:  # the learner state stays replicated, so the step's signature is stable
            rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
            new_state, metrics = jax.lax.with_sharding_constraint((new_state, metrics), rep)
        return new_state, metrics

    return iteration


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


def init_learner(strategy: Strategy, theta0, key, params=None) -> LearnerState:
    params = strategy.default_params() if params is None else params
    k_init = jax.random.fold_in(key, 2**31 - 1)  # never an iteration's index
    return LearnerState(strategy=strategy.init(k_init, jnp.asarray(theta0, jnp.float32), params), key=key,
                        iteration=jnp.zeros((), jnp.int32))


def run_scan(iteration, state: LearnerState, hp: HyperParams, num_iterations: int):
    """A whole run as one lax.scan; returns (final state, metrics stacked over iterations)."""
    return jax.lax.scan(lambda st, _: iteration(st, hp), state, None, length=num_iterations)


# ---------------------------------------------------------------------------------------------- checkpoints


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, incompatible with the run, or unreadable."""


class NoCheckpoint(CheckpointError):
    """No checkpoint was written yet (a run stopped before its first one, or during that first write)."""


class NoIntactCheckpoint(NoCheckpoint):
    """Checkpoints were written, but none can be restored."""


class CheckpointMismatch(CheckpointError):
    """A readable checkpoint of another run (other shapes or fields): an older one will not fit either."""


def _to_tree(state: LearnerState, metrics_so_far: dict, get=distributed.to_host) -> dict:
    """Host (NumPy) arrays only, so a checkpoint carries no device layout and restores on any device count."""
    leaves = jax.tree_util.tree_flatten_with_path(get(state.strategy))[0]
    return dict(strategy={jax.tree_util.keystr(path) or "root": np.asarray(v) for path, v in leaves},
                key=np.asarray(get(jax.random.key_data(state.key))),
                iteration=np.asarray(get(state.iteration)),
                metrics={k: np.asarray(v) for k, v in metrics_so_far.items()})


def _manager_options(**kw):
    """Orbax's options; over several processes process 0 alone reads and writes checkpoints (no barrier)."""
    import orbax.checkpoint as ocp

    if distributed.process_count() > 1:
        kw["multiprocessing_options"] = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})
    return ocp.CheckpointManagerOptions(**kw)


def save_checkpoint(directory: str, step: int, state: LearnerState, metrics_so_far: dict) -> None:
    """Over several processes only process 0 writes checkpoints (orbax writes host arrays from process 0 alone);
    every process must call this (the state is gathered from all)."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    tree = _to_tree(state, metrics_so_far)
    if distributed.process_index() != 0:
        return
    with signals_deferred(), ocp.CheckpointManager(directory, options=_manager_options(max_to_keep=2)) as mgr:
        mgr.save(step, args=ocp.args.StandardSave(tree))
        mgr.wait_until_finished()


@contextlib.contextmanager
def signals_deferred(signums=(signal.SIGINT, signal.SIGTERM)):
    """SIGINT and SIGTERM arriving inside the block are handled when it ends, by the handlers that were in place.
    A checkpoint save is one: orbax runs it as coroutines on its own threads, and an interrupt raised between
    creating and awaiting them leaves them unawaited (warnings at exit) and the step half written; a restore is
    another (it only reads). Outside the main thread (where Python delivers signals) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list = []
    previous = {s: signal.signal(s, lambda signum, frame: caught.append((signum, frame))) for s in signums}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for signum, frame in caught[:1]:  # the first one, as it would have been handled
            handler = previous[signum]
            if callable(handler):
                handler(signum, frame)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


def _short(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".split())  # orbax/TensorStore errors are multi-kB dumps
    return text if len(text) <= limit else text[:limit] + " ..."


def load_checkpoint(directory: str, template: LearnerState, log: Callable[[str], None] | None = print):
    """:func:`load_checkpoint_here`; over several processes process 0 reads its checkpoints (from its run folder)
    and sends the result, or the error, to the others (all must call it together)."""
    if distributed.process_count() == 1:
        return load_checkpoint_here(directory, template, log)
    if distributed.process_index() == 0:
        try:
            step, state, metrics = load_checkpoint_here(directory, template, log)
            payload = ("ok", step, _to_tree(state, {}, get=jax.device_get), metrics)  # this process's arrays
        except Exception as exc:  # noqa: BLE001 - every process raises it, below
            payload = ("error", type(exc).__name__, str(exc))
    else:
        payload = None
    payload = distributed.broadcast_from_0(payload)
    if payload[0] == "error":
        kinds = {c.__name__: c for c in (NoIntactCheckpoint, NoCheckpoint, CheckpointMismatch)}
        raise kinds.get(payload[1], CheckpointError)(payload[2])
    _, step, tree, metrics = payload
    _, state, _ = _from_raw(tree, step, directory, template)
    return step, state, metrics


def load_checkpoint_here(directory: str, template: LearnerState, log: Callable[[str], None] | None = print):
    """Restore the newest intact checkpoint in ``directory`` into the structure of ``template``; returns (step,
    state, metrics dict). A newest checkpoint that cannot be read (cut off mid-write, damaged) is passed over for
    the next older one, with a warning through ``log`` naming both; only when none can be read is it an error."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    if not os.path.isdir(directory):
        raise NoCheckpoint(f"no checkpoint folder at {directory!r}: nothing to resume")
    try:
        mgr = ocp.CheckpointManager(directory, options=_manager_options())
        steps = sorted(mgr.all_steps(), reverse=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"cannot read the checkpoints in {directory!r}: {_short(exc)}") from None
    if not steps:
        mgr.close()
        raise NoCheckpoint(f"no checkpoint in {directory!r}: nothing to resume")
    failed, broken = [], []
    try:
        for step in steps:
            try:
                with signals_deferred():  # as a save: an interrupt in orbax's restore leaves coroutines unawaited
                    raw = mgr.restore(step)
                step, state, metrics = _from_raw(raw, step, directory, template)
            except CheckpointMismatch:
                raise
            except Exception as exc:  # noqa: BLE001 - whatever broke it, try the next older one
                failed.append(f"checkpoint {step} ({_short(exc)})")
                broken.append(step)
                # a fresh manager for the next: after restoring an empty step folder (a kill as orbax made it)
                # orbax 0.11's manager returns the next step's tree wrapped as {'default': ...}
                mgr.close()
                mgr = ocp.CheckpointManager(directory, options=_manager_options())
                continue
            if failed:
                for b in broken:  # the run continues from ``step``: orbax would save no step up to the broken ones
                    shutil.rmtree(os.path.join(directory, str(b)), ignore_errors=True)
                if log:
                    log(f"warning: {'; '.join(failed)} in {directory!r} could not be restored (removed); resumed "
                        f"from the newest intact checkpoint, {step}")
            return step, state, metrics
    finally:
        mgr.close()
    if len(failed) == 1:
        raise NoIntactCheckpoint(f"{failed[0].replace(' (', ' is corrupt or unreadable (', 1)} in {directory!r}")
    raise NoIntactCheckpoint(f"no checkpoint in {directory!r} can be restored: {'; '.join(failed)}")


def _from_raw(raw, step: int, directory: str, template: LearnerState):
    try:
        stored = raw["strategy"]
        paths, treedef = jax.tree_util.tree_flatten_with_path(template.strategy)
        leaves = []
        for path, want in paths:
            name = jax.tree_util.keystr(path) or "root"
            if name not in stored:
                raise CheckpointMismatch(f"checkpoint {step} in {directory!r} does not fit this run: it has no {name}")
            got = np.asarray(stored[name])
            want_shape = np.shape(want)
            want_dtype = np.dtype(want.dtype if hasattr(want, "dtype") else np.asarray(want).dtype)
            if got.shape != want_shape or got.dtype != want_dtype:  # (the template may span several processes)
                raise CheckpointMismatch(f"checkpoint {step} in {directory!r} does not fit this run: {name} has "
                                      f"shape {got.shape} {got.dtype}, the run needs {want_shape} {want_dtype}")
            leaves.append(jnp.asarray(got))
        extra = set(stored) - {jax.tree_util.keystr(p) or "root" for p, _ in paths}
        if extra:
            raise CheckpointMismatch(f"checkpoint {step} in {directory!r} does not fit this run: it holds "
                                  f"{sorted(extra)} the run's strategy does not have")
        key = jax.random.wrap_key_data(jnp.asarray(raw["key"]))
        iteration = jnp.asarray(raw["iteration"], jnp.int32)
        metrics = {k: np.asarray(v) for k, v in raw.get("metrics", {}).items()}
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"it lacks the learner state: {_short(exc)}") from None
    if iteration.shape != np.shape(template.iteration) or not bool(np.all(np.asarray(iteration) == step)):
        raise CheckpointMismatch(f"checkpoint {step} in {directory!r} holds iteration "
                                 f"{np.asarray(iteration).tolist()}, the run needs shape {np.shape(template.iteration)}")
    state = LearnerState(strategy=jax.tree_util.tree_unflatten(treedef, leaves), key=key, iteration=iteration)
    return step, state, metrics


def run_loop(iteration_jit, state: LearnerState, hp: HyperParams, num_iterations: int, *,
             rollouts_per_iteration: int, checkpoint_dir: str | None = None, checkpoint_every: int = 0,
             resume: bool = False, log: Callable[[str], None] | None = print, max_iterations: int | None = None,
             on_iteration: Callable[[int, dict], None] | None = None, place: Callable | None = None):
    """The same iterations as :func:`run_scan`, one compiled call each, with progress and checkpoints.

    ``max_iterations`` stops early after that many iterations of this call (to test interruption);
    ``on_iteration(i, metrics_row)`` is called after each iteration (e.g. to append to metrics.csv); the
    metrics include ``wall_s``, the measured seconds of that iteration;
    ``place(state)`` puts a restored state where the compiled step expects it (its devices).
    Returns (final state, metrics dict of arrays over all iterations so far).
    """
    history: dict[str, list] = {}
    start = 0
    if resume:
        if checkpoint_dir is None:
            raise CheckpointError("--resume needs a checkpoint folder")
        start, state, old = load_checkpoint(checkpoint_dir, state, log=log)
        if place is not None:
            state = place(state)
        for k, v in old.items():
            if len(v) != start:
                raise CheckpointError(f"checkpoint {start} in {checkpoint_dir!r} has no complete metric {k!r}")
            history[k] = list(v)
        if log:
            log(f"resumed from iteration {start} in {checkpoint_dir}")
    t_start = time.perf_counter()
    done = 0
    for it in range(start, num_iterations):
        if max_iterations is not None and done >= max_iterations:
            break
        t0 = time.perf_counter()
        distributed.barrier()  # over several processes: each iteration starts together (no-op with one)
        state, m = iteration_jit(state, hp)
        row = {k: np.asarray(v) for k, v in flat_metrics(distributed.to_host(m)).items()}
        dt = time.perf_counter() - t0
        done += 1
        row["wall_s"] = np.asarray(dt)  # measured per iteration (all seeds of a vmapped run together)
        for k, v in row.items():
            history.setdefault(k, []).append(v)
        if on_iteration is not None:
            on_iteration(it, row)
        if log:
            left = (time.perf_counter() - t_start) / done * (num_iterations - it - 1)
            f = lambda k: float(np.mean(row[k]))  # noqa: E731 - the mean over seeds of a vmapped run
            warn = "  [all returns zero: theta unchanged]" if np.all(row.get("all_zero", False)) else ""
            log(f"iter {it + 1:4d}/{num_iterations}: return mean {f('mean_return'):.3g} max "
                f"{float(np.max(row['max_return'])):.3g}, success {100 * f('success_rate'):5.1f} % (mean policy "
                f"{100 * f('mean_policy_success'):5.1f} %), {rollouts_per_iteration / dt:7.1f} rollouts/s, "
                f"{left:6.0f} s left{warn}")
        if checkpoint_dir and checkpoint_every and ((it + 1) % checkpoint_every == 0 or it + 1 == num_iterations):
            save_checkpoint(checkpoint_dir, it + 1, state, {k: np.stack(v) for k, v in history.items()})
    return state, {k: np.stack(v) for k, v in history.items()}
