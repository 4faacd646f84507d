"""The paper's pipeline, once (DESIGN §1): imitation -> phase (a) -> ybar -> phase (b) -> evaluation.

:func:`run` takes a :class:`mjx_ballcup.config.Config` and a run folder; ``mjx-ballcup learn`` and
``experiments/reproduce.py`` both call it (or its parts). Layout of a run folder (paths inside are relative):

  config.json                 the Config (``config.load`` reads it back into an equal Config)
  meta.json                   provenance: package version, git commit, jax / mujoco / mjx versions, XLA flags,
                              devices, date, command line
  status.json                 running / finished / failed, the phase and iteration reached (written atomically)
  imitation.json              the imitated primitive's first nominal attempt
  phase_a/, phase_b/          metrics.csv (appended every iteration; a seed column with seeds > 1),
                              checkpoints/, policy.npz (policy_seedK.npz for every seed K with seeds > 1);
                              phase_a/nominal.npz, the nominal rollout ybar is fitted to
  eval.json                   held-out success of the final policy (none / PD / learned coupling) per noise level
  summary.json                trials, success, timings

Also here: the policy file (``policy.npz``), the evaluator of a policy over perturbed starts, Wilson intervals.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import functools
import json
import math
import os
import platform
import subprocess
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import config as config_lib
from mjx_ballcup import coupling, distributed, dmp, imitation, strategies, train
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup import physics as physics_lib

# ------------------------------------------------------------------------------------------------ provenance


def _git_commit() -> str | None:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _cpu_model() -> str:
    """The CPU's model name (platform.processor() is empty on Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def meta(command: list[str] | None = None) -> dict:
    """Where and with what a result was made."""
    import mujoco

    import mjx_ballcup
    from mjx_ballcup.physics import c as c_physics
    from mjx_ballcup.physics import mjx as mjx_physics

    try:
        from importlib.metadata import version

        mjx_version = version("mujoco-mjx")
    except Exception:  # noqa: BLE001
        mjx_version = getattr(mjx_physics.mjx, "__version__", None)
    return dict(package="mjx_ballcup", version=mjx_ballcup.__version__, git_commit=_git_commit(),
                jax=jax.__version__, mujoco=mujoco.__version__, mujoco_mjx=mjx_version,
                python=platform.python_version(), machine=platform.machine(), processor=_cpu_model(),
                cpu_count=os.cpu_count(), devices=[str(d) for d in jax.devices()],
                process=dict(index=jax.process_index(), count=jax.process_count()),
                xla_flags=os.environ.get("XLA_FLAGS", ""), c_engine=c_physics.engine(),
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                command=list(sys.argv if command is None else command))


def write_json(path: str, obj) -> None:
    """Write JSON atomically (a reader never sees half a file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def read_json(path: str, default=None):
    if not os.path.exists(path):
        return default
    with open(path) as f:
        return json.load(f)


def write_meta(folder: str, command: list[str] | None = None, **extra) -> dict:
    os.makedirs(folder, exist_ok=True)
    m = meta(command) | extra
    write_json(os.path.join(folder, "meta.json"), m)
    return m


# --------------------------------------------------------------------------------------- primitive and task


def coupled_config(cfg: config_lib.Config) -> coupling.CoupledConfig:
    p = cfg.primitive
    return coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=p.num_kernels), num_coupling_kernels=p.num_coupling_kernels,
                                  control_dt=cfg.rollout.control_dt)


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


def coupling_variant(coupled, primitive, weights: coupling.CoupledWeights, which: str, **gains):
    """The same w with no coupling ('none'), the PD coupling ('hand', gains as given), or as given ('learned')."""
    if which == "none":
        return coupling.zero_coupling(coupled, weights.w)
    if which == "hand":
        return coupling.hand_tuned(coupled, primitive, weights.w, **gains)
    if which == "learned":
        return weights
    raise ValueError(f"coupling must be none, hand or learned, got {which!r}")


def policy_rollout(env, coupled, rollout_cfg: rollout_lib.RolloutConfig, backend: str = physics_lib.DEFAULT, *,
                   record_qpos: bool = False):
    """The closed-loop rollout of the coupled primitive: (PolicyParams, data0) -> (Trajectory, final data)."""
    return env_lib.make_rollout(env, coupling.make_policy(coupled, env_lib.external_variable), rollout_cfg,
                                backend=backend, record_qpos=record_qpos)


def single_rollout(env, coupled, rollout_cfg=rollout_lib.RolloutConfig(), backend=physics_lib.DEFAULT):
    """One jitted single rollout (recording qpos, for rendering) per (task, primitive structure, rollout config,
    physics): compiled once, reused (the nominal rollouts, Fig. 5 and the video share it)."""
    return _single_rollout(env, coupled, rollout_cfg, physics_lib.resolve(backend))


@functools.lru_cache(maxsize=8)
def _single_rollout(env, coupled, rollout_cfg, backend):
    return jax.jit(policy_rollout(env, coupled, rollout_cfg, backend, record_qpos=True))


def nominal_rollout(env, coupled, params, rollout_cfg=rollout_lib.RolloutConfig(), data0=None, backend=physics_lib.DEFAULT):
    """One rollout of ``params`` from the nominal start (or ``data0``); returns (Trajectory, TaskSignals)."""
    traj, _ = single_rollout(env, coupled, rollout_cfg, backend)(params, env.mjx_data0 if data0 is None else data0)
    return traj, env_lib.signals(env, traj)


def make_problem(env, coupled: coupling.CoupledConfig, primitive: coupling.Primitive,
                 weights: coupling.CoupledWeights, rollout_cfg: rollout_lib.RolloutConfig, backend: str = physics_lib.DEFAULT):
    """The learning problem over the flat vector of ``weights``: (train.Problem, theta0 (D,), unravel)."""
    vec, unravel, group = coupling.flatten(weights)
    ro = policy_rollout(env, coupled, rollout_cfg, backend)
    problem = train.Problem(
        reset=lambda key, task: env_lib.reset(key, env, task),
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


def hyper_params(strategy, phase: config_lib.PhaseConfig, alpha: float) -> train.HyperParams:
    return train.HyperParams(strategy=strategy.default_params(), task=env_lib.noise(phase.noise_scale, alpha))


def phase_key(seed: int, name: str, tag: int | None = None) -> jax.Array:
    """The PRNG key of phase ``name`` of seed ``seed`` (``tag`` replaces the phase's default tag ord(name))."""
    return jax.random.fold_in(jax.random.key(seed), ord(name) if tag is None else tag)


# ------------------------------------------------------------------------------------------------ policy files


class PolicyFileError(ValueError):
    """A policy file that is missing, unreadable or inconsistent."""


def save_policy(path: str, coupled: coupling.CoupledConfig, params: coupling.PolicyParams, meta: dict | None = None):
    arrays = {}
    for group, tree in (("weights", params.weights), ("cup", params.primitive.cup), ("ybar", params.primitive.ybar)):
        for k, v in tree._asdict().items():
            arrays[f"{group}.{k}"] = np.asarray(v)
    config = dict(num_kernels=coupled.dmp.num_kernels, num_dofs=coupled.dmp.num_dofs,
                  alpha_h=coupled.dmp.alpha_h, alpha_g=coupled.dmp.alpha_g, beta_g=coupled.dmp.beta_g,
                  overlap=coupled.dmp.overlap, num_coupling_kernels=coupled.num_coupling_kernels,
                  external_dims=coupled.external_dims, control_dt=coupled.control_dt, substeps=coupled.substeps)
    np.savez(path, config=json.dumps(config), meta=json.dumps(meta or {}), **arrays)


def load_policy(path: str):
    """Returns (CoupledConfig, PolicyParams, meta)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            config = json.loads(str(f["config"]))
            meta_ = json.loads(str(f["meta"]))
            arrays = {k: np.asarray(f[k]) for k in f.files if "." in k}
    except FileNotFoundError:
        raise PolicyFileError(f"no policy file at {path!r}") from None
    except Exception as exc:  # noqa: BLE001 - zipfile, pickle refusal, JSON, ...: all one message
        raise PolicyFileError(f"{path!r} is not a readable policy file ({demo_lib.npz_problem(exc)})") from None
    try:
        dcfg = dmp.DMPConfig(**{k: config[k] for k in ("num_kernels", "num_dofs", "alpha_h", "alpha_g", "beta_g",
                                                           "overlap")})
        coupled = coupling.CoupledConfig(dmp=dcfg, num_coupling_kernels=config["num_coupling_kernels"],
                                         external_dims=config["external_dims"], control_dt=config["control_dt"],
                                         substeps=config["substeps"])
        get = lambda cls, group: cls(**{k: jnp.asarray(arrays[f"{group}.{k}"]) for k in cls._fields})
        weights = get(coupling.CoupledWeights, "weights")
        prim = coupling.Primitive(cup=get(dmp.DMPParams, "cup"), ybar=get(dmp.DMPParams, "ybar"))
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyFileError(f"{path!r} lacks a field of a policy or has a bad config: {exc}") from None
    n, k, m, dy = dcfg.num_kernels, dcfg.num_dofs, coupled.num_coupling_kernels, coupled.external_dims
    expect = {"w": (n, k), "kappa": (m, k, dy), "delta": (m, k, dy)}
    for name, shape in expect.items():
        if getattr(weights, name).shape != shape:
            raise PolicyFileError(f"{path!r}: {name} has shape {getattr(weights, name).shape}, expected {shape}")
    for leaf in jax.tree.leaves((weights, prim)):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise PolicyFileError(f"{path!r} contains NaN or inf parameters")
    check_physical(coupling.PolicyParams(weights, prim), where=repr(path))
    return coupled, coupling.PolicyParams(weights, prim), meta_


# bounds of a physically meaningful policy: imitation and learning here give weights up to ~7e3 (ybar's forcing
# weights) and coupling gains up to ~2e3, positions within ~1.2 m of the base; 1e6 and 5 m leave a wide margin and
# still refuse a policy whose numbers can only saturate every torque (1e30 weights, w x 1e4)
MAX_WEIGHT = 1e6
MAX_POSITION = 5.0  # m, |start|, |goal| of a DMP in world coordinates


def check_physical(params: coupling.PolicyParams, where: str = "policy") -> None:
    """Refuse non-physical parameters with a PolicyFileError naming the field: tau <= 0, a weight beyond
    MAX_WEIGHT, a start or goal beyond MAX_POSITION."""
    for group, tree in (("weights", params.weights), ("cup", params.primitive.cup), ("ybar", params.primitive.ybar)):
        for k, v in tree._asdict().items():
            v = np.asarray(v)
            if k == "tau" and not np.all(v > 0):
                raise PolicyFileError(f"{where}: {group}.tau = {v} must be > 0 (the primitive's duration)")
            if k in ("start", "goal") and np.max(np.abs(v), initial=0) > MAX_POSITION:
                raise PolicyFileError(f"{where}: {group}.{k} reaches {np.max(np.abs(v)):.3g} m, beyond "
                                      f"{MAX_POSITION:g} m of the arm's base: not a position the arm can reach")
            if k in ("w", "kappa", "delta") and np.max(np.abs(v), initial=0) > MAX_WEIGHT:
                raise PolicyFileError(f"{where}: {group}.{k} has a weight of {np.max(np.abs(v)):.3g}, beyond "
                                      f"{MAX_WEIGHT:g}: such a policy only saturates the torques")


# ------------------------------------------------------------------------------------------------- evaluation


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def make_evaluator(env, coupled, rollout_cfg: rollout_lib.RolloutConfig = rollout_lib.RolloutConfig(),
                   sharding=None, chunk_size: int = 256, backend: str = physics_lib.DEFAULT):
    """jitted (PolicyParams, keys (B,), TaskParams) -> TaskSignals (B,), the policy shared by the batch (one per
    structure: the policy's numbers are arguments, so every policy of that structure reuses it, however the
    arguments were spelled: positional or keyword). A backend that cannot be sharded runs on one device."""
    backend = physics_lib.resolve(backend)
    if not physics_lib.shardable(backend):
        sharding = None
    return _evaluator(env, coupled, rollout_cfg, sharding, chunk_size, backend)


@functools.lru_cache(maxsize=16)
def _evaluator(env, coupled, rollout_cfg, sharding, chunk_size, backend):
    ro = policy_rollout(env, coupled, rollout_cfg, backend)

    @jax.jit
    def evaluate(params, keys, task):
        data = jax.vmap(lambda k: env_lib.reset(k, env, task))(keys)

        def single(p, alpha, d):
            traj, _ = ro(p, d)
            return env_lib.signals(env, traj, alpha)

        return rollout_lib.map_batch(single, data, shared=(params, task.alpha), sharding=sharding,
                                     chunk_size=chunk_size)

    return evaluate


def success_rows(evaluate, params_by_coupling: dict, noise_scales, num: int, seed: int, alpha: float = env_lib.ALPHA,
                 log=print) -> list[dict]:
    """Success with 95 % Wilson intervals for each coupling and noise level on ``num`` held-out starts of ``seed``.

    The batch is padded to whole shards; the extra starts are dropped (the first ``num`` are the same starts for
    every device count)."""
    ndev = len(jax.devices())
    n_ = num + (-num) % ndev
    keys = jax.random.split(jax.random.key(seed), n_)
    rows = []
    for which, params in params_by_coupling.items():
        for scale in noise_scales:
            args = distributed.replicate((params, keys, env_lib.noise(scale, alpha)), rollout_lib.batch_sharding().mesh)
            sig = distributed.to_host(evaluate(*args))
            k = int(np.sum(sig.success[:num]))
            lo, hi = wilson_interval(k, num)
            rows.append(dict(coupling=which, noise_scale=float(scale), n=num, successes=k, success_rate=k / num,
                             ci95=[lo, hi], mean_return=float(np.mean(sig.ret[:num])),
                             diverged=int(np.sum(sig.diverged[:num]))))
            if log:
                log(f"  {which:8s} noise {env_lib.describe_noise(scale):22s}: success {100 * k / num:5.1f} % "
                    f"[{100 * lo:.1f}, {100 * hi:.1f}] of {num}")
    return rows


def success_by_level(env, coupled, rollout_cfg, params_list, levels, num: int, seed: int,
                     backend: str = physics_lib.DEFAULT) -> list[dict]:
    """:func:`success_rows` of each policy (``policy``: its index) at each noise level on ``num`` held-out starts of
    ``seed``; level 0 is the nominal start, evaluated once (n = 1)."""
    rows = []
    for level in levels:
        n = 1 if level == 0 else num
        ev = make_evaluator(env, coupled, rollout_cfg, sharding=rollout_lib.sharding_for(n + (-n) % len(jax.devices())),
                            chunk_size=256, backend=backend)
        for i, p in enumerate(params_list):
            rows += [r | dict(policy=i) for r in success_rows(ev, {"p": p}, (level,), n, seed, log=None)]
    return rows


def first_and_consistent(success: np.ndarray) -> tuple[int | None, int | None]:
    """(iteration of the first success, iteration from which every later one succeeds), 1-based; None: never."""
    ok = np.asarray(success) >= 1
    first = int(np.argmax(ok)) + 1 if ok.any() else None
    if not ok[-1]:
        return first, None
    fails = np.flatnonzero(~ok)
    return first, (int(fails[-1]) + 2 if len(fails) else 1)


def seed_table(rows: list[dict]) -> dict:
    """{noise level: median, min, max and per-policy success rates} of :func:`success_by_level`'s rows."""
    by = {}
    for r in rows:
        by.setdefault(r["noise_scale"], []).append(r["success_rate"])
    return {lvl: dict(median=float(np.median(v)), min=float(np.min(v)), max=float(np.max(v)), per_seed=v)
            for lvl, v in by.items()}


def record_invocation(out: str, stages, *, physics: str | None = None, **extra) -> None:
    """``out/meta.json`` of a multi-stage experiment folder: the machine and versions of :func:`meta`, ``extra``, and
    every invocation so far in order (date, commit, command, stages). ``physics`` (a resolved backend) is recorded,
    and a folder whose results were computed on another physics is refused (SystemExit naming both)."""
    before = read_json(os.path.join(out, "meta.json"), {}) or {}
    if physics is not None:
        if before.get("physics") not in (None, physics):
            raise SystemExit(f"{out} holds results on the {before['physics']!r} physics and this run's is "
                             f"{physics!r}: name another --out, or --backend {before['physics']}")
        extra["physics"] = physics
    history = before.get("invocations", [])
    m = meta()
    history.append(dict(date=m["date"], git_commit=m["git_commit"], command=m["command"], stages=list(stages)))
    write_meta(out, invocations=history, **extra)


def evaluate(policy, *, noise_scales=(1.0, 2.0), num: int = 1000, seed: int = 1_000_003,
             couplings=("learned",), gains: dict | None = None, horizon: int = 200, env=None, log=print,
             backend: str = physics_lib.DEFAULT) -> list[dict]:
    """Held-out success of a policy (a policy.npz path, or (CoupledConfig, PolicyParams)) per coupling and noise.

    ``gains`` are the PD coupling's (kp, kd, t_on) for the 'hand' rows (default: coupling.hand_tuned's);
    ``backend`` the physics (:data:`mjx_ballcup.physics.CHOICES`)."""
    coupled, params = load_policy(policy)[:2] if isinstance(policy, (str, os.PathLike)) else policy
    env = env_lib.load() if env is None else env
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    ev = make_evaluator(env, coupled, rcfg, sharding=rollout_lib.sharding_for(num + (-num) % len(jax.devices())),
                        backend=backend)
    variants = {c: coupling.PolicyParams(coupling_variant(coupled, params.primitive, params.weights, c,
                                                          **(gains or {})), params.primitive) for c in couplings}
    return success_rows(ev, variants, noise_scales, num, seed, log=log)


# ------------------------------------------------------------------------------------------------- run folders


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (nothing to resume, another config, another writer)."""


LOCK_FILE = ".lock"


@contextlib.contextmanager
def folder_lock(folder: str):
    """Hold an exclusive OS lock (``flock``) on ``folder/.lock`` for the block: one writer per run folder.

    The lock belongs to the open file, so the kernel releases it when the holder exits in any way (kill -9
    included): a stale ``.lock`` file of a dead process locks nothing. The file names its holder (pid, host, start
    time, command) for the message a second writer gets.
    """
    import fcntl
    import socket

    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, LOCK_FILE)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
            except (ValueError, UnicodeDecodeError):
                holder = {}
            who = ", ".join(f"{k} {holder[k]}" for k in ("pid", "host", "since") if k in holder) or "unknown"
            raise RunFolderError(f"run folder {folder!r} is in use by another process ({who}); wait for it to "
                                 "finish or use another --out") from None
        info = json.dumps(dict(pid=os.getpid(), host=socket.gethostname(),
                               since=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                               command=sys.argv[:8])).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, info, 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor drops the lock


def set_status(out: str, state: str, **fields) -> None:
    old = read_json(os.path.join(out, "status.json"), {}) or {}
    write_json(os.path.join(out, "status.json"), old | dict(state=state, updated=time.time()) | fields)


class MetricsWriter:
    """metrics.csv of a phase, appended every iteration (one row per seed with seeds > 1)."""

    def __init__(self, path: str, trials_per_iteration: int, seeds: int):
        self.path, self.per, self.seeds = path, trials_per_iteration, seeds
        self.fields = None

    def _rows(self, it: int, row: dict):
        keys = [k for k in row if k != "wall_s"]
        for s in range(self.seeds):
            vals = [float(np.asarray(row[k]).reshape(-1)[s]) for k in keys]
            yield ([it + 1, (it + 1) * self.per] + ([s] if self.seeds > 1 else []) + vals
                   + [float(row.get("wall_s", float("nan")))])

    def header(self, row_keys) -> list[str]:
        keys = [k for k in row_keys if k != "wall_s"]
        return ["iteration", "trials"] + (["seed"] if self.seeds > 1 else []) + keys + ["wall_s"]

    def rewrite(self, history: dict):
        """The file anew from a history of metrics (as restored from a checkpoint)."""
        n = len(next(iter(history.values()))) if history else 0
        with open(self.path, "w", newline="") as f:
            w = csv.writer(f)
            if n:
                w.writerow(self.header(history))
            for i in range(n):
                w.writerows(self._rows(i, {k: v[i] for k, v in history.items()}))
        self.fields = list(history) if n else None

    def append(self, it: int, row: dict):
        new = self.fields is None
        if not new:  # the file's column order (a restored history's may differ from a fresh row's)
            if set(row) != set(self.fields):
                raise ValueError(f"metrics {sorted(row)} do not fit {self.path}'s columns {sorted(self.fields)}")
            row = {k: row[k] for k in self.fields}
        with open(self.path, "w" if new else "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(self.header(row))
                self.fields = list(row)
            w.writerows(self._rows(it, row))


_PROGRAMS: dict = {}  # compiled phase steps of this process, see run_phase


def _digest(tree) -> str:
    import hashlib

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        h.update(str((a.shape, a.dtype)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class PhaseResult(NamedTuple):
    params: coupling.PolicyParams  # the (first) seed's final policy
    all_params: list  # every seed's PolicyParams
    info: dict  # trials, wall-clock, success summary (JSON-able)
    metrics: dict  # metric name -> (iterations,) or (iterations, seeds)


def check_sweep(phases) -> None:
    """A sweep's phases differ only in their strategy's traced numbers (one program serves them all), else
    ValueError naming the first field that differs."""
    def structure(ph):
        return dataclasses.replace(ph, strategy=None), strategies.program_key(ph.strategy)

    ref = structure(phases[0])
    for ph in phases[1:]:
        got = structure(ph)
        if got != ref:
            diff = [f.name for f in dataclasses.fields(ph) if f.name != "strategy"
                    and getattr(ph, f.name) != getattr(phases[0], f.name)] or ["strategy (a field that is not traced, "
                                                                               "or which groups are searched)"]
            raise ValueError(f"a sweep's phases must differ only in their strategy's traced numbers; {diff[0]} "
                             "differs")


def run_phase(name: str, out: str, cfg: config_lib.Config, phase: config_lib.PhaseConfig, env, coupled, weights,
              primitive, *, checkpoint_every: int = 10, resume: bool = False, log=print, key_tag: int | None = None,
              host_sharding: bool = True, sweep=None) -> PhaseResult:
    """One learning phase into ``out/phase_NAME``: PoWER (or the configured strategy) over ``weights``.

    With ``cfg.seeds`` > 1 the seeds run as one vmapped program (split over the host devices), stepped one
    compiled iteration at a time (checkpoints, progress); with one seed the batch of rollouts is split instead.
    ``sweep`` (PhaseConfigs differing from ``phase`` only in their strategy's traced numbers, ``phase`` first):
    every value x every seed as runs of the one vmapped program, the hyper-parameters batched with the states;
    run r is value r // cfg.seeds with seed cfg.seed + r % cfg.seeds (the same keys for every value); the
    result's all_params, metrics and per-run info are in that order (:func:`split_sweep` cuts them per value).
    """
    folder = os.path.join(out, f"phase_{name}")
    os.makedirs(folder, exist_ok=True)
    ndev = len(jax.devices())
    nseeds = cfg.seeds
    values = list(sweep) if sweep else [phase]
    if sweep:
        if values[0] != phase:
            raise ValueError("a sweep's first phase must be the phase run")
        check_sweep(values)
    runs = len(values) * nseeds
    host_sharding = host_sharding and physics_lib.shardable(cfg.task.backend)
    # the compiled step closes over the primitive's numbers: one per (structure, numbers), reused in this process
    # (the strategy's traced numbers, e.g. a learning rate of a sweep, are arguments: they share the program)
    program_key = (id(env), coupled, cfg.rollout, cfg.task.backend, cfg.task.alpha, dataclasses.replace(
        phase, iterations=1, strategy=None), strategies.program_key(phase.strategy), nseeds, ndev, host_sharding,
        _digest((weights, primitive)), len(values) if sweep and runs > 1 else None)
    cached = _PROGRAMS.get(program_key)
    if cached is None:
        problem, theta0, unravel = make_problem(env, coupled, primitive, weights, cfg.rollout, cfg.task.backend)
        strategy = make_strategy(phase, problem, theta0.size)
    else:
        problem, theta0, unravel, strategy, step = cached
    sz = sizes(phase)
    hps = [hyper_params(make_strategy(v, problem, theta0.size), v, cfg.task.alpha) for v in values]  # the numbers
    batched = bool(sweep) and runs > 1  # the hyper-parameters carry the runs' axis
    hp = jax.tree.map(lambda *a: jnp.stack([x for x in a for _ in range(nseeds)]), *hps) if batched else hps[0]
    hp_axis = 0 if batched else None
    if runs == 1:
        sharding = rollout_lib.sharding_for(sz.batch_size) if host_sharding else None
        iteration = train.make_iteration(problem, sz, strategy, sharding=sharding)
        state = train.init_learner(strategy, theta0, phase_key(cfg.seed, name, key_tag), hp.strategy)
        if sharding is not None:  # the learner state is replicated over the devices the rollouts use
            rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
            state, hp = distributed.put((state, hp), rep)
            place = lambda st: distributed.put(st, rep)
        else:
            place = None
        step_fn = iteration
    else:
        iteration = train.make_iteration(problem, sz, strategy, sharding=None)
        keys = jnp.stack([phase_key(cfg.seed + i % nseeds, name, key_tag) for i in range(runs)])
        state = jax.vmap(lambda k, h: train.init_learner(strategy, theta0, k, h), in_axes=(0, hp_axis))(
            keys, hp.strategy)
        step_fn = jax.vmap(iteration, in_axes=(0, hp_axis))
        seed_sh = rollout_lib.batch_sharding(ndev) if host_sharding and ndev > 1 and runs % ndev == 0 else None
        if seed_sh is not None:
            spec, rep = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
            step_fn = jax.shard_map(step_fn, mesh=seed_sh.mesh, in_specs=(spec, spec if batched else rep),
                                    out_specs=spec, check_vma=False)
            state = distributed.put(state, seed_sh)
            if batched:
                hp = distributed.put(hp, seed_sh)
            place = lambda st: distributed.put(st, seed_sh)
        else:
            place = None
    log(f"phase ({name}): {strategy.name}, {theta0.size} parameters, {sz.rollouts_per_iteration} rollouts per "
        f"iteration (+{sz.batch_size - sz.rollouts_per_iteration} for the mean policy), {phase.iterations} "
        f"iterations, {nseeds} seed(s){f' x {len(values)} hyper-parameter value' + 's' * (len(values) > 1) if sweep else ''}, noise "
        f"{env_lib.describe_noise(phase.noise_scale)}; compiling ...")
    t0 = time.perf_counter()
    if cached is None:
        step = jax.jit(step_fn).lower(state, hp).compile()
        _PROGRAMS[program_key] = (problem, theta0, unravel, strategy, step)
    compile_s = time.perf_counter() - t0
    log(f"compiled in {compile_s:.1f} s" if cached is None else "compiled earlier in this process, reused")
    writer = MetricsWriter(os.path.join(folder, "metrics.csv"), sz.rollouts_per_iteration, runs)
    hist = None
    if resume:
        try:
            _, _, hist = train.load_checkpoint(os.path.join(folder, "checkpoints"), state, log=None)
        except train.NoIntactCheckpoint as exc:  # every checkpoint damaged: start again (the same numbers)
            log(f"warning: {exc}; phase ({name}) starts again from iteration 0")
        except train.NoCheckpoint:  # stopped before its first checkpoint: the phase starts again, same numbers
            log(f"phase ({name}): no checkpoint was written yet; it starts from iteration 0")
    if hist is not None:
        writer.rewrite(hist)
    else:
        resume = False
        if os.path.exists(writer.path):
            os.remove(writer.path)

    def on_iteration(it, row):
        writer.append(it, row)
        set_status(out, "running", phase=name, iteration=it + 1, iterations=phase.iterations)

    t0 = time.perf_counter()
    state, metrics = train.run_loop(step, state, hp, phase.iterations, rollouts_per_iteration=sz.rollouts_per_iteration
                                    * runs, checkpoint_dir=os.path.join(folder, "checkpoints"),
                                    checkpoint_every=checkpoint_every, resume=resume, log=log,
                                    on_iteration=on_iteration, place=place)
    wall = time.perf_counter() - t0
    means = np.asarray(distributed.to_host(jax.vmap(strategy.mean)(state.strategy) if runs > 1
                                           else strategy.mean(state.strategy)))
    means = means.reshape(runs, -1)
    all_params = [coupling.PolicyParams(unravel(jnp.asarray(m)), primitive) for m in means]
    for i, p in enumerate(all_params):
        save_policy(policy_file(folder, i, cfg.seed, nseeds if sweep else None), coupled, p,
                    dict(phase=name, iterations=phase.iterations, seed=cfg.seed + i % nseeds, strategy=strategy.name)
                    | (dict(value_index=i // nseeds) if sweep else {}))
    succ = np.asarray(metrics["mean_policy_success"]).reshape(len(metrics["mean_policy_success"]), -1)  # (it, seeds)
    firsts = [int(np.argmax(col >= 1.0)) + 1 if np.any(col >= 1.0) else None for col in succ.T]
    per = sz.rollouts_per_iteration
    info = dict(iterations=phase.iterations, rollouts_per_iteration=per, trials=phase.iterations * per,
                compile_s=compile_s, wall_s=wall, seeds=nseeds,
                first_iteration_mean_policy_all_success=firsts[0] if runs == 1 else firsts,
                trials_to_first_all_success=(None if firsts[0] is None else firsts[0] * per) if runs == 1 else
                [None if f is None else f * per for f in firsts],
                final_mean_policy_success=(float(succ[-1, 0]) if runs == 1 else succ[-1].tolist()) if len(succ)
                else None)
    if sweep:
        info["sweep_values"] = len(values)
    return PhaseResult(all_params[0], all_params, info, metrics)


def chunk_for(batch: int, seeds: int, per_device: int = 256) -> int:
    """A chunk size with which runs per device x chunk stays within one device's good vmap size (map_batch)."""
    ndev = len(jax.devices())
    runs = seeds // ndev if seeds % ndev == 0 else seeds
    return max(1, min(batch, per_device // max(1, runs)))


def is_finished_program(folder: str, cfg: config_lib.Config) -> bool:
    """Whether ``folder`` holds a finished run of ``cfg`` (its config.json read with today's defaults: a field added
    since the run, at its default, is the same program)."""
    status = read_json(os.path.join(folder, "status.json"), {}) or {}
    try:
        same = config_lib.load(os.path.join(folder, "config.json")) == cfg
    except (OSError, config_lib.ConfigError):
        same = False
    return status.get("state") == "finished" and same


def run_program(folder: str, cfg: config_lib.Config, phase_name: str, env, coupled, weights, primitive, *,
                log=print, sweep=None, **extra) -> PhaseResult:
    """One learning phase of ``cfg`` (all its seeds as one program) in a run folder of its own, or, when the folder
    holds a finished run of the same config, its result read back (a rerun skips finished programs). ``sweep``:
    the phase configs of a hyper-parameter sweep (:func:`run_phase`; config.json holds the first value's,
    sweep.json every value's), its runs in run_phase's order."""
    phases = list(sweep) if sweep else None
    if phases:
        cfg = dataclasses.replace(cfg, **{f"phase_{phase_name}": phases[0]})
        want = json.loads(json.dumps([dataclasses.asdict(ph) for ph in phases]))
    sweep_path = os.path.join(folder, "sweep.json")
    if is_finished_program(folder, cfg) and (not phases or (read_json(sweep_path, {}) or {}).get("phases") == want):
        log(f"finished earlier, skipped (delete {folder} to run it again)")
        return load_phase_result(folder, phase_name, len(phases or [0]) * cfg.seeds, cfg.seed,
                                 sweep_seeds=cfg.seeds if phases else None)
    with folder_lock(folder):
        config_lib.save(cfg, os.path.join(folder, "config.json"))
        if phases:
            write_json(sweep_path, dict(phases=want, runs="value-major: run r is value r // seeds, seed seed + r % "
                                        "seeds (metrics.csv's seed column is r)"))
        write_meta(folder, **extra)
        set_status(folder, "running")
        res = run_phase(phase_name, folder, cfg, getattr(cfg, f"phase_{phase_name}"), env, coupled, weights,
                        primitive, checkpoint_every=0, log=log, sweep=phases)
        set_status(folder, "finished", info={phase_name: res.info})
    return res


def split_sweep(res: PhaseResult, values: int, seeds: int) -> list[PhaseResult]:
    """A sweep's result (:func:`run_phase` with ``sweep``) cut per value: each as a program of ``seeds`` seeds
    would return it (metrics (iterations, seeds), or (iterations,) with one seed; per-run info lists likewise)."""
    out = []
    for v in range(values):
        sl = slice(v * seeds, (v + 1) * seeds)
        metrics = {}
        for k, a in res.metrics.items():
            a2 = np.asarray(a).reshape(len(a), -1)
            if a2.shape[1] != values * seeds:  # one number per iteration for all runs (wall_s)
                metrics[k] = np.asarray(a)
            else:
                metrics[k] = a2[:, sl] if seeds > 1 else a2[:, sl.start]
        info = {k: (x[sl] if seeds > 1 else x[sl.start]) if isinstance(x, list) and len(x) == values * seeds else x
                for k, x in res.info.items()}
        params = res.all_params[sl]
        out.append(PhaseResult(params[0], params, info, metrics))
    return out


def run_sweep(folder: str, cfg: config_lib.Config, phase_name: str, phases, env, coupled, weights, primitive, *,
              log=print, **extra) -> list[PhaseResult]:
    """A hyper-parameter sweep: phase ``phase_name`` of ``cfg`` at each of ``phases`` (the phase configs of the
    values, differing only in traced numbers) x ``cfg.seeds`` seeds, ONE vmapped program in one run folder
    (:func:`run_program` with ``sweep``); one PhaseResult per value."""
    phases = list(phases)
    res = run_program(folder, cfg, phase_name, env, coupled, weights, primitive, log=log, sweep=phases, **extra)
    return split_sweep(res, len(phases), cfg.seeds)


def extend_program(folder: str, cfg: config_lib.Config, env, coupled, weights, primitive, *, checkpoint_every: int,
                   log=print, **extra) -> PhaseResult:
    """Phase (b) of ``cfg`` in its run folder, continued from the folder's last checkpoint when it has one: one run
    extended on resume to each of a rising sequence of ``cfg.phase_b.iterations`` (learning curves evaluated at
    points; with ``checkpoint_every`` the last point, the numbers are those of one run to the last point)."""
    n_it = cfg.phase_b.iterations
    with folder_lock(folder):
        config_lib.save(cfg, os.path.join(folder, "config.json"))
        write_meta(folder, **extra)
        set_status(folder, "running", iterations=n_it)
        res = run_phase("b", folder, cfg, cfg.phase_b, env, coupled, weights, primitive,
                        checkpoint_every=checkpoint_every,
                        resume=os.path.isdir(os.path.join(folder, "phase_b", "checkpoints")), log=log)
        set_status(folder, "finished", iterations=n_it)
    return res


def policy_file(folder: str, index: int, seed: int, sweep_seeds: int | None = None) -> str:
    """The policy file of a phase folder's ``index``-th run of a program whose first seed is ``seed``: the seed's,
    or with ``sweep_seeds`` (a sweep of that many seeds per value) value index // sweep_seeds's."""
    if sweep_seeds:
        return os.path.join(folder, f"policy_value{index // sweep_seeds}_seed{seed + index % sweep_seeds}.npz")
    return os.path.join(folder, "policy.npz" if index == 0 else f"policy_seed{seed + index}.npz")


def load_phase_result(out: str, name: str, seeds: int, seed: int = 0, sweep_seeds: int | None = None) -> PhaseResult:
    """A finished phase read back from its run folder (policies, metrics.csv, the info in status.json); ``seeds``:
    its runs (a sweep's: values x ``sweep_seeds``)."""
    folder = os.path.join(out, f"phase_{name}")
    all_params = [load_policy(policy_file(folder, i, seed, sweep_seeds))[1] for i in range(seeds)]
    with open(os.path.join(folder, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    keys = [k for k in rows[0] if k not in ("iteration", "trials", "seed")]
    its = sorted({int(r["iteration"]) for r in rows})
    metrics = {}
    for k in keys:
        a = np.zeros((len(its), seeds))
        for r in rows:
            a[int(r["iteration"]) - 1, int(r["seed"]) if seeds > 1 else 0] = float(r[k])  # the seed's index
        metrics[k] = a if seeds > 1 else a[:, 0]
    info = (read_json(os.path.join(out, "status.json"), {}) or {}).get("info", {}).get(name, {})
    return PhaseResult(all_params[0], all_params, info, metrics)


class RunResult(NamedTuple):
    out: str
    config: config_lib.Config
    policy: str  # path of the final policy (phase b's, or phase a's when phase b is skipped)
    summary: dict


def _check_folder(out: str, cfg: config_lib.Config, resume: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunFolderError(f"--out {out!r} is a file, not a folder")
    cfg_path = os.path.join(out, "config.json")
    if resume:
        if not os.path.exists(cfg_path):
            raise RunFolderError(f"--resume: {cfg_path} does not exist (no run to resume)")
        try:
            old = config_lib.load(cfg_path)
        except config_lib.ConfigError as exc:
            raise RunFolderError(f"--resume: {exc}") from None
        d = {k: v for k, v in config_lib.diff(old, cfg).items() if k not in _extensions(old, cfg)}
        if d:
            shown = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in d.items())
            raise RunFolderError(f"--resume with a config that differs from the run's config.json: {shown}")


def _extensions(old: config_lib.Config, new: config_lib.Config) -> set:
    """The config fields by which ``new`` extends the run of ``old``: more iterations of a phase."""
    return {f"phase_{p}.iterations" for p in ("a", "b")
            if getattr(new, f"phase_{p}").iterations > getattr(old, f"phase_{p}").iterations}


def _reopen_extended(out: str, cfg: config_lib.Config, done: set, log) -> None:
    """On a resume that asks for more iterations: reopen the extended phase (and what follows it), which then
    continues from its last checkpoint exactly as a run started with that many iterations would."""
    ext = _extensions(config_lib.load(os.path.join(out, "config.json")), cfg)
    if "phase_a.iterations" in ext and ("b" in done or os.path.isdir(os.path.join(out, "phase_b"))):
        raise RunFolderError("--resume with more phase (a) iterations after phase (b) started: phase (b) learned "
                             "from the shorter phase (a); start a new run folder instead")
    for field, reopen in (("phase_a.iterations", {"a"}), ("phase_b.iterations", {"b", "eval"})):
        if field in ext and done & reopen:
            log(f"extending the run: {field} {getattr(cfg, field.split('.')[0]).iterations}; "
                f"{', '.join(sorted(done & reopen))} reopened")
            done -= reopen


def run(cfg: config_lib.Config | None = None, out: str = "runs/default", *, phases: str = "both",
        resume: bool = False, checkpoint_every: int = 10, log=print, command: list[str] | None = None) -> RunResult:
    """The paper's pipeline into the run folder ``out`` (see the module docstring); returns a :class:`RunResult`.

    ``phases``: "a", "b" (from the folder's phase_a/policy.npz) or "both". ``resume`` continues from the newest
    checkpoints and skips finished phases (the config must equal the folder's config.json).
    """
    cfg = config_lib.default_config() if cfg is None else cfg
    # "auto" physics becomes the backend it stands for here (C MuJoCo on the CPU), so that config.json names it and a
    # resume on another machine is refused rather than continued on other physics
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, backend=physics_lib.resolve(cfg.task.backend)))
    if distributed.process_count() > 1 and not physics_lib.shardable(cfg.task.backend):
        raise config_lib.ConfigError(
            f"task.backend {cfg.task.backend} runs on one JAX device and does not split over the "
            f"{distributed.process_count()} processes (each would run the whole program): use --task.backend mjx")
    if phases not in ("a", "b", "both"):
        raise ValueError(f"phases must be a, b or both, got {phases!r}")
    out = distributed.run_folder(out)  # over several processes: process k > 0 writes out/process_k
    _check_folder(out, cfg, resume)
    with folder_lock(out):
        _check_folder(out, cfg, resume)  # again, now that no other writer can change the folder
        return _run_locked(cfg, out, phases, resume, checkpoint_every, log, command)


def _run_locked(cfg, out, phases, resume, checkpoint_every, log, command) -> RunResult:
    status = read_json(os.path.join(out, "status.json"), {}) if resume else {}
    done = set(status.get("finished_phases", []))
    if resume:
        _reopen_extended(out, cfg, done, log)
        before = len((read_json(os.path.join(out, "meta.json"), {}) or {}).get("devices", []))
        if before and before != len(jax.devices()):
            log(f"resuming on {len(jax.devices())} host device(s), the run started on {before}: the checkpoints hold "
                "no device layout, but the batch splits differently: float32 rounding differs and grows through the "
                "contacts, so the result may differ from an uninterrupted run as much as a run on the other device "
                "count does (measured: about 1e-5 of the largest coupling gain after one resumed tiny iteration)")
    config_lib.save(cfg, os.path.join(out, "config.json"))
    write_meta(out, command)
    set_status(out, "running", finished_phases=sorted(done))
    try:
        summary = _run(cfg, out, phases, resume, checkpoint_every, log, done)
    except BaseException as exc:
        set_status(out, "failed", error=f"{type(exc).__name__}: {exc}"[:500])
        raise
    set_status(out, "finished", finished_phases=sorted(done))
    policy = os.path.join(out, "phase_b" if phases in ("b", "both") else "phase_a", "policy.npz")
    return RunResult(out, cfg, policy, summary)


def _run(cfg, out, phases, resume, checkpoint_every, log, done: set) -> dict:
    env = load_env(cfg)
    coupled = coupled_config(cfg)
    sum_path = os.path.join(out, "summary.json")
    summary = read_json(sum_path, {}) if resume else {}
    common = dict(checkpoint_every=checkpoint_every, log=log)

    def finish(phase):
        done.add(phase)
        set_status(out, "running", finished_phases=sorted(done))
        write_json(sum_path, summary)

    if phases in ("a", "both"):
        if "a" in done:
            log("phase (a): finished earlier, skipped")
        else:
            demo = demo_lib.load(cfg.task.demonstration)
            weights, prim = imitate(coupled, demo)
            _, sig = nominal_rollout(env, coupled, coupling.PolicyParams(weights, prim), cfg.rollout,
                                     backend=cfg.task.backend)
            imitation_success = bool(sig.success)
            log(f"imitation: first nominal attempt return {float(sig.ret):.3g}, ball in cup: {imitation_success}")
            write_json(os.path.join(out, "imitation.json"), dict(nominal_return=float(sig.ret),
                                                                 nominal_success=imitation_success))
            res = run_phase("a", out, cfg, cfg.phase_a, env, coupled, weights, prim, resume=resume, **common)
            traj, sig = nominal_rollout(env, coupled, res.params, cfg.rollout, backend=cfg.task.backend)
            np.savez(os.path.join(out, "phase_a", "nominal.npz"),
                     **{k: np.asarray(v) for k, v in traj._asdict().items() if v is not None})
            summary["phase_a"] = res.info | dict(imitation_success=imitation_success,
                                                 final_nominal_success=bool(sig.success),
                                                 final_nominal_return=float(sig.ret))
            log(f"phase (a): nominal success {bool(sig.success)} after {res.info['trials']} trials")
            finish("a")
    if phases in ("b", "both"):
        path_a = os.path.join(out, "phase_a", "policy.npz")
        coupled_a, params_a, _ = load_policy(path_a)
        if "b" in done:
            log("phase (b): finished earlier, skipped")
        else:
            traj, sig = nominal_rollout(env, coupled_a, params_a, cfg.rollout, backend=cfg.task.backend)
            if not bool(sig.success):
                log("warning: phase (a)'s policy does not catch the ball on the nominal start; ybar is fitted to a "
                    "failed trajectory")
            prim = refit_ybar(coupled_a, params_a.primitive, traj)
            weights = coupling_variant(coupled_a, prim, params_a.weights, cfg.primitive.coupling_init,
                                       **hand_gains(cfg))
            res = run_phase("b", out, cfg, cfg.phase_b, env, coupled_a, weights, prim, resume=resume, **common)
            summary["phase_b"] = res.info
            finish("b")
        if cfg.evaluation.num and "eval" not in done:
            _, params_b, _ = load_policy(os.path.join(out, "phase_b", "policy.npz"))
            log(f"held-out evaluation ({cfg.evaluation.num} starts of seed {cfg.evaluation.seed} per row):")
            t0 = time.perf_counter()
            base = params_a.weights  # 'none' and 'hand' keep phase (a)'s w, 'learned' is phase (b)'s
            variants = {}
            for c in cfg.evaluation.couplings:
                w = params_b.weights if c == "learned" else coupling_variant(
                    coupled_a, params_b.primitive, base, c, **hand_gains(cfg))
                variants[c] = coupling.PolicyParams(w, params_b.primitive)
            n = cfg.evaluation.num
            ev = make_evaluator(env, coupled_a, cfg.rollout, backend=cfg.task.backend,
                                sharding=rollout_lib.sharding_for(n + (-n) % len(jax.devices())))
            rows = success_rows(ev, variants, cfg.evaluation.noise_scales, n, cfg.evaluation.seed,
                                cfg.task.alpha, log=log)
            write_json(os.path.join(out, "eval.json"), dict(seed=cfg.evaluation.seed, rows=rows,
                                                            policy="phase_b/policy.npz"))
            summary["evaluation"] = dict(seconds=time.perf_counter() - t0, learned={
                f"x{r['noise_scale']:g}": r["success_rate"] for r in rows if r["coupling"] == "learned"})
            finish("eval")
    write_json(sum_path, summary)
    log(f"wrote {out}/summary.json")
    return summary
