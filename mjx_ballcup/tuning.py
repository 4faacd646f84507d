"""The tuned PD baseline: the interpretable PD coupling (:func:`mjx_ballcup.coupling.hand_tuned`) with its gains
searched on training starts, so that the learned coupling is compared with a baseline tuned as seriously.

Searched: the position gain of the horizontal axes (kp_x, kp_y) and of the vertical axis (kp_z), the velocity
gains (kd_x, kd_y, kd_z) and the onset t_on, seven numbers ``theta`` (:class:`PDGains`). The search is the
cross-entropy method of :mod:`mjx_ballcup.strategies.cem` behind the package's Strategy interface. Every
candidate of an iteration runs on the same perturbed starts (common random numbers: candidates differ by their
gains, not by their luck), fresh starts each iteration; the fitness is the success rate on those starts plus
``return_weight`` x the mean return (at the training noise most gains succeed or fail alike; the return orders
them within a success count). All candidates x starts of an iteration are one vmapped, jitted program.

The starts come from a training seed; held-out evaluation uses other seeds.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup import coupling, physics, seeds
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.strategies import cem
from mjx_ballcup.types import Evaluation

# the search that chose the shipped tuned PD (experiments/robust.py pd) and retunes it under a condition
# (experiments/realistic.py pd): five CEM runs on training starts of seed 11 at 4x the paper's stds, each iteration's
# mean scored on 200 validation starts at 4x and 5x (both from the shipped phase-(a) policy reproduce_a_hand);
# SEARCH_QUICK: the scripts' tiny sizes for a smoke test
SEARCH = dict(noise_scale=4.0, seed=11, iterations=16, candidates=24, starts=96, restarts=5,
              validation=dict(seed=seeds.VALIDATION_SEED, num=200, levels=(4.0, 5.0)))
SEARCH_QUICK = dict(iterations=1, candidates=4, starts=4, restarts=2,
                    validation=dict(SEARCH["validation"], num=4, levels=(3.0,)))


class PDGains(NamedTuple):
    kp: jax.Array  # (3,) m/s^2 per m, axes x, y, z
    kd: jax.Array  # (3,) m/s^2 per m/s
    t_on: jax.Array  # () s, onset


GROUP = np.array([0, 0, 1, 2, 2, 2, 3])  # theta's groups: kp_xy, kp_z, kd, t_on (each with its own search std)
DEFAULT_SIGMA = (80.0, 40.0, 3.0, 0.15)  # the search's initial std per group
DEFAULT_START = (150.0, 150.0, 0.0, 2.0, 2.0, 0.0, 0.1)  # theta the search starts from


def from_vector(theta) -> PDGains:
    """theta (7,) -> gains; horizontal position gains, velocity gains and onset are kept >= 0."""
    theta = jnp.asarray(theta, jnp.float32)
    kp = jnp.concatenate([jnp.maximum(theta[:2], 0.0), theta[2:3]])
    return PDGains(kp=kp, kd=jnp.maximum(theta[3:6], 0.0), t_on=jnp.maximum(theta[6], 0.0))


def as_dict(gains: PDGains) -> dict:
    return dict(kp=[float(v) for v in np.asarray(gains.kp)], kd=[float(v) for v in np.asarray(gains.kd)],
                t_on=float(gains.t_on))


def from_dict(d: dict) -> PDGains:
    return PDGains(kp=jnp.asarray(d["kp"], jnp.float32), kd=jnp.asarray(d["kd"], jnp.float32),
                   t_on=jnp.float32(d["t_on"]))


def overrides(gains: dict) -> dict:
    """The config overrides (``primitive.hand_*``) that start phase (b) from ``gains`` (as :func:`as_dict` writes
    them: a search record's ``gains``)."""
    return {"primitive.hand_kp": tuple(gains["kp"]), "primitive.hand_kd": tuple(gains["kd"]),
            "primitive.hand_t_on": gains["t_on"]}


def pd_weights(coupled, primitive, w, gains: PDGains) -> coupling.CoupledWeights:
    return coupling.hand_tuned(coupled, primitive, w, kp=gains.kp, kd=gains.kd, t_on=gains.t_on)


@functools.lru_cache(maxsize=4)
def make_candidate_evaluator(env, coupled, rollout_cfg=rollout_lib.RolloutConfig(), sharding=None,
                             chunk_size: int = 256, backend: str = physics.DEFAULT, perceived: bool = False,
                             uncertain: bool = False):
    """jitted (PolicyParams (the base w), thetas (C, 7), starts (P,), :func:`mjx_ballcup.build.start`'s for
    ``perceived`` / ``uncertain``) -> TaskSignals (C, P)."""
    from mjx_ballcup import build

    ro = build.policy_rollout(env, coupled, rollout_cfg, backend, perceived=perceived, uncertain=uncertain)
    if not physics.shardable(backend):
        sharding = None  # the C backend runs on one JAX device (mjx_ballcup.physics.shardable)

    @jax.jit
    def evaluate(params, thetas, data):
        c, p = thetas.shape[0], jax.tree.leaves(data)[0].shape[0]
        weights = jax.vmap(lambda th: pd_weights(coupled, params.primitive, params.weights.w, from_vector(th)))(thetas)
        rep = lambda x: jnp.repeat(x, p, axis=0)  # noqa: E731  candidate-major
        tile = lambda x: jnp.tile(x, (c,) + (1,) * (x.ndim - 1))  # noqa: E731
        flat_w = jax.tree.map(rep, weights)
        flat_d = jax.tree.map(tile, data)

        def single(w_, d):
            traj, _ = ro(coupling.PolicyParams(w_, params.primitive), d)
            return env_lib.signals(env, traj, env_lib.ALPHA)

        sig = rollout_lib.map_batch(single, flat_w, flat_d, sharding=sharding, chunk_size=chunk_size)
        return jax.tree.map(lambda x: x.reshape((c, p) + x.shape[1:]), sig)

    return evaluate


class SearchResult(NamedTuple):
    gains: PDGains  # the search's final mean
    history: list  # per iteration: mean theta, elite fitness, best fitness, seconds


def search(env, coupled, params: coupling.PolicyParams, *, noise_scale: float, seed: int, iterations: int = 8,
           candidates: int = 24, starts: int = 96, elite_fraction: float = 0.25, return_weight: float = 100.0,
           start=DEFAULT_START, sigma=DEFAULT_SIGMA, log=print, backend: str = physics.DEFAULT,
           validate=None, condition=None) -> SearchResult:
    """CEM over the PD coupling's seven gains on training starts of ``seed`` at ``noise_scale`` x the paper's stds.

    ``params`` gives the primitive and its w (the coupling is replaced). Returns the final mean's gains.
    ``validate``: thetas (C, 7) -> success (C, levels) on held-out starts, applied to each iteration's mean (its
    history's ``validation_success``: the search's convergence, measured on starts it never sees). ``condition``: a
    :class:`mjx_ballcup.config.Config` whose task's perception and uncertain model the rollouts run under (None:
    the simulator's ball, the nominal model).
    """
    from mjx_ballcup import build

    n = candidates * starts
    sharding = rollout_lib.sharding_for(n) if physics.shardable(backend) else None
    perceived, uncertain, task_of = _condition(condition)
    ev = make_candidate_evaluator(env, coupled, rollout_lib.RolloutConfig(control_dt=coupled.control_dt), sharding,
                                  backend=physics.resolve(backend), perceived=perceived, uncertain=uncertain)
    strat = cem.make(cem.Config(sigma=tuple(sigma), elite_fraction=elite_fraction, smoothing=0.7, std_add=0.05),
                     7, candidates, group=GROUP)
    hp = strat.default_params()
    key = jax.random.key(seed)
    state = strat.init(key, jnp.asarray(start, jnp.float32), hp)
    task = task_of(noise_scale)
    history = []
    for it in range(iterations):
        t0 = time.perf_counter()
        key, k_ask, k_start = jax.random.split(key, 3)
        thetas, state = strat.ask(k_ask, state, hp)
        data = jax.vmap(lambda k: build.start(env, k, task, perceived, uncertain))(jax.random.split(k_start, starts))
        sig = jax.device_get(ev(*jax.device_get((params, thetas, data))))  # host arrays: placed by the program
        fitness = np.mean(sig.success, axis=1) + return_weight * np.mean(sig.ret, axis=1)
        state, metrics = strat.tell(state, thetas, Evaluation(log_ret=jnp.asarray(fitness, jnp.float32),
                                                              log_rewards=None), hp)
        mean = from_vector(state.mean)
        row = dict(iteration=it + 1, gains=as_dict(mean), elite_fitness=float(metrics.elite_fitness),
                   best_success=float(np.max(np.mean(sig.success, axis=1))),
                   mean_success=float(np.mean(sig.success)), seconds=time.perf_counter() - t0)
        if validate is not None:
            row["validation_success"] = [float(x) for x in validate(np.asarray(state.mean)[None])[0]]
        history.append(row)
        if log:
            g = row["gains"]
            log(f"  pd search {it + 1}/{iterations}: kp {g['kp'][0]:.0f} {g['kp'][1]:.0f} {g['kp'][2]:.0f}  "
                f"kd {g['kd'][0]:.1f} {g['kd'][1]:.1f} {g['kd'][2]:.1f}  t_on {g['t_on']:.2f}  best candidate "
                f"{100 * row['best_success']:.0f} %, all {100 * row['mean_success']:.0f} %  ({row['seconds']:.0f} s)"
                + (f"; mean on validation {' '.join(f'{100 * x:.1f}' for x in row['validation_success'])} %"
                   if validate is not None else ""))
    return SearchResult(gains=from_vector(state.mean), history=history)


# the runs' starts (kp x y z, kd x y z, t_on): the earlier search's basin; higher gains; low gains, a late onset;
# moderate gains with damping, a middle onset; a strong y gain switched on latest
RESTARTS = (DEFAULT_START, (300.0, 300.0, 60.0, 6.0, 6.0, 3.0, 0.0), (80.0, 80.0, -20.0, 0.0, 0.0, 0.0, 0.3),
            (120.0, 120.0, 0.0, 3.0, 3.0, 0.0, 0.2), (40.0, 150.0, 10.0, 0.0, 0.0, 0.0, 0.45))
GRID_STEPS = tuple(x / 2 for x in DEFAULT_SIGMA)  # the local grid's step per group: half the search's initial std
PLAIN_KP = (100.0, 150.0, 200.0, 250.0, 300.0, 400.0)  # the plain grid: kp on x and y only, kd 0, from t = 0
MARGIN_SE = 2.0  # a candidate replaces the incumbent only if better on validation by this many paired std errors


def _clip(theta) -> np.ndarray:
    """theta as :func:`from_vector` reads it (the kept-positive entries clipped), float32."""
    t = np.asarray(theta, np.float32).copy()
    t[[0, 1, 3, 4, 5, 6]] = np.maximum(t[[0, 1, 3, 4, 5, 6]], 0.0)
    return t


def local_grid(theta) -> np.ndarray:
    """(n, 7): ``theta``, then each group (:data:`GROUP`) moved by -2, -1, 1, 2 steps (:data:`GRID_STEPS`) with the
    others fixed, then the plain two-gain grid (:data:`PLAIN_KP`); clipped as the coupling reads them, none twice."""
    pts = [_clip(theta)]
    for g, step in enumerate(GRID_STEPS):
        for d in (-2, -1, 1, 2):
            t = np.asarray(theta, np.float32).copy()
            t[GROUP == g] += d * step
            pts.append(_clip(t))
    pts += [np.array([kp, kp, 0, 0, 0, 0, 0], np.float32) for kp in PLAIN_KP]
    out = []
    for t in pts:
        if not any(np.array_equal(t, o) for o in out):
            out.append(t)
    return np.stack(out)


def _condition(condition):
    """(perceived, uncertain, noise scale -> TaskParams) of a condition's Config (None: the nominal task)."""
    if condition is None:
        return False, False, env_lib.noise
    p, m = condition.perception_params(), condition.model_params()
    return condition.task.perceived, condition.task.uncertain, lambda s: env_lib.noise(s, perception=p, model=m)


def make_validator(env, coupled, params: coupling.PolicyParams, *, seed: int, num: int, levels,
                   backend: str = physics.DEFAULT, condition=None):
    """thetas (C, 7) -> success (C, levels, num) of each gain vector on the ``num`` held-out starts of ``seed`` per
    level: the starts :func:`mjx_ballcup.evaluation.success_rows` draws for that seed (under ``condition``, as
    :func:`search`)."""
    from mjx_ballcup import build, evaluation

    backend = physics.resolve(backend)
    perceived, uncertain, task_of = _condition(condition)
    ev = make_candidate_evaluator(env, coupled, rollout_lib.RolloutConfig(control_dt=coupled.control_dt),
                                  rollout_lib.sharding_for(num) if physics.shardable(backend) else None,
                                  backend=backend, perceived=perceived, uncertain=uncertain)
    keys = evaluation.start_keys(num, seed)
    data = [jax.vmap(lambda k, s=s: build.start(env, k, task_of(s), perceived, uncertain))(keys) for s in levels]

    def validate(thetas) -> np.ndarray:
        thetas = jnp.asarray(thetas, jnp.float32)
        return np.stack([np.asarray(jax.device_get(ev(*jax.device_get((params, thetas, d)))).success, bool)
                         for d in data], axis=1)

    return validate


def choose(validate, runs: list, incumbent=None) -> tuple[np.ndarray, list, dict]:
    """The gains a converged search ships: each run's final mean, the local grid around the best of them and the
    ``incumbent`` scored on the same validation starts; the best by mean success, unless an incumbent is given and
    the best beats it by no more than :data:`MARGIN_SE` paired standard errors (then the incumbent: the best of
    ~30 candidates on one set of starts is flattered by its pick). Returns (theta, grid rows, choice)."""
    finals = np.stack([np.asarray(r["theta"], np.float32) for r in runs])
    s_fin = validate(finals)
    best_run = int(np.argmax(s_fin.mean(axis=(1, 2))))
    grid = local_grid(finals[best_run])
    s_grid = validate(grid)
    thetas = np.concatenate([finals, grid])
    succ = np.concatenate([s_fin, s_grid]).reshape(len(thetas), -1).astype(float)  # (C, levels x starts)
    names = [f"run {i}" for i in range(len(finals))] + [f"grid {i}" for i in range(len(grid))]
    grid_rows = [dict(gains=as_dict(from_vector(t)), validation_success=[float(x) for x in s.mean(-1)])
                 for t, s in zip(grid, s_grid, strict=True)]
    best = int(np.argmax(succ.mean(1)))  # the first of equals: a run's final before a grid point
    best_s = [float(x) for x in np.concatenate([s_fin, s_grid])[best].mean(-1)]
    choice = dict(source=names[best], validation_success=best_s, best=names[best], best_validation_success=best_s)
    theta = thetas[best]
    if incumbent is not None:
        s_inc = validate(np.asarray(incumbent, np.float32)[None])[0]
        d = succ[best] - s_inc.reshape(-1).astype(float)
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
        choice |= dict(incumbent_validation_success=[float(x) for x in s_inc.mean(-1)],
                       margin=float(d.mean()), paired_se=se)
        if not d.mean() > MARGIN_SE * se:
            choice |= dict(source="incumbent", validation_success=choice["incumbent_validation_success"])
            theta = np.asarray(incumbent, np.float32)
    return theta, grid_rows, choice


def rollouts_spent(rec: dict) -> dict:
    """The rollouts a search's record spent: training (each run's iterations x candidates x starts) and validation
    (each run's scored means, and every choice's candidates: the runs' finals, the grid and the incumbent)."""
    val = rec.get("validation")
    per = 0 if not val else val["num"] * len(val["levels"])
    runs = rec.get("runs") or [dict(history=rec["history"])]
    chosen = [e["choice"].get("candidates", e["restarts"] + len(e["grid"]) + ("margin" in e["choice"]))
              for e in rec.get("earlier_choices", []) + ([dict(rec, restarts=len(runs))] if "choice" in rec else [])]
    return dict(training=len(runs) * rec["iterations"] * rec["candidates"] * rec["starts"],
                validation=per * (sum(len(r["history"]) for r in runs if "validation_success" in r["history"][-1])
                                  + sum(chosen)))


def search_into(out: str, policy: str, *, noise_scale: float, seed: int, iterations: int, candidates: int,
                starts: int, restarts: int = 1, validation: dict | None = None, incumbent: dict | None = None,
                backend: str = physics.DEFAULT, log=print, command=None, task: dict | None = None) -> dict:
    """:func:`search` on the w and primitive of ``policy`` (a file or a shipped name), its record written to
    ``out/pd_search.json`` (gains, history, settings, seconds, rollouts spent, the policy's name; provenance in
    ``out/meta.json``; ``out/report.md``); a rerun with the same settings returns the record without searching, one
    with other settings is refused.

    ``restarts`` runs of the search from :data:`RESTARTS` (run r with seed ``seed + r``); with ``validation``
    (dict seed, num, levels: held-out starts) each iteration's mean is scored on them (its convergence), and the
    gains shipped are :func:`choose`'s: the runs' finals, a local grid and ``incumbent`` (gains as
    :func:`as_dict` writes them) on those starts. A rerun with more restarts (all else the same, with validation)
    extends the search: only the new runs run, and the choice over all runs replaces the record's earlier choice
    only if it beats it by more than :data:`MARGIN_SE` paired std errors (the earlier choice is its incumbent; the
    earlier choices stay in the record). ``task``: dotted ``task.*`` changes (a perception, an uncertain model:
    :func:`mjx_ballcup.conditions.task_config`) that every rollout of the search and its validation runs under."""
    import os

    from mjx_ballcup import policyfile, provenance, runfolder

    if not 1 <= restarts <= len(RESTARTS):
        raise ValueError(f"restarts must be 1 to {len(RESTARTS)} (the starts of tuning.RESTARTS), got {restarts}")
    if incumbent is not None and validation is None:
        raise ValueError("an incumbent is compared on validation starts: give validation too")
    val = None if validation is None else dict(seed=int(validation["seed"]), num=int(validation["num"]),
                                               levels=[float(x) for x in validation["levels"]])
    settings = dict(noise_scale=float(noise_scale), seed=int(seed), iterations=int(iterations),
                    candidates=int(candidates), starts=int(starts), base_policy=policy,
                    physics=physics.resolve(backend))
    if restarts > 1 or val is not None:  # the keys of a one-run search stay as they were: its record opens
        settings |= dict(restarts=int(restarts), validation=val, incumbent=incumbent)
    if task:  # (a nominal search's record has no such key)
        settings["task"] = {k: list(v) if isinstance(v, tuple) else v for k, v in task.items()}
    path = os.path.join(out, "pd_search.json")
    held = runfolder.read_json(path, None)
    if held is not None:
        have = {k: held.get(k) for k in settings} | ({"task": held["task"]} if held.get("task") else {})
        if have == settings:
            return held
        extends = (val is not None and held.get("runs") and have | dict(restarts=restarts) == settings
                   and held["restarts"] < restarts)
        if not extends:
            raise ValueError(f"{path} holds a search with {have}, not {settings}: name another folder (a rerun "
                             "may only add restarts to a validated search)")
    os.makedirs(out, exist_ok=True)
    provenance.record_invocation(out, ["pd"], physics=settings["physics"], command=command)
    coupled, params, _ = policyfile.load_policy(policyfile.resolve(policy))
    env = env_lib.load()
    condition = None
    if task:
        from mjx_ballcup import conditions

        condition = conditions.task_config(task, coupled.control_dt, settings["physics"])
    validate = None if val is None else make_validator(env, coupled, params, seed=val["seed"], num=val["num"],
                                                       levels=val["levels"], backend=settings["physics"],
                                                       condition=condition)
    score = None if validate is None else (lambda th: validate(th).mean(-1))  # noqa: E731
    t0 = time.perf_counter()
    runs = list(held["runs"]) if held else []
    for r in range(len(runs), restarts):
        log(f"pd search run {r} from {list(RESTARTS[r])}, seed {seed + r}:")
        res = search(env, coupled, params, noise_scale=noise_scale, seed=seed + r, iterations=iterations,
                     candidates=candidates, starts=starts, log=log, backend=settings["physics"], start=RESTARTS[r],
                     validate=score, condition=condition)
        theta = np.concatenate([np.asarray(res.gains.kp), np.asarray(res.gains.kd), [float(res.gains.t_on)]])
        runs.append(dict(start=list(RESTARTS[r]), seed=seed + r, gains=as_dict(res.gains), history=res.history,
                         theta=[float(x) for x in theta]))
    rec = settings | dict(gains=runs[0]["gains"], history=runs[0]["history"])
    if validate is not None:
        earlier = held["gains"] if held else incumbent
        inc = None if earlier is None else np.concatenate([earlier["kp"], earlier["kd"], [earlier["t_on"]]])
        theta, grid, choice = choose(validate, runs, inc)
        choice["candidates"] = len(runs) + len(grid) + (inc is not None)
        if held:
            choice["incumbent"] = f"the choice of the first {held['restarts']} runs"
            rec["earlier_choices"] = held.get("earlier_choices", []) + [dict(
                restarts=held["restarts"], gains=held["gains"], grid=held["grid"], choice=held["choice"])]
        rec |= dict(gains=as_dict(from_vector(theta)), runs=runs, grid=grid, choice=choice)
        log(f"pd search: chose {choice['source']} {rec['gains']}")
    rec["seconds"] = (held["seconds"] if held else 0.0) + time.perf_counter() - t0
    rec["rollouts"] = rollouts_spent(rec)
    runfolder.write_json(path, rec)
    write_report(out)
    return rec


def write_report(out: str) -> str:
    """``out/report.md`` from ``out/pd_search.json``: the settings, each run's validation score per iteration (its
    convergence), the local grid and the choice."""
    import json
    import os

    from mjx_ballcup import runfolder

    rec = json.load(open(os.path.join(out, "pd_search.json")))
    spent = rollouts_spent(rec)
    g = lambda d: (f"kp {' '.join(f'{x:.0f}' for x in d['kp'])}, kd {' '.join(f'{x:.1f}' for x in d['kd'])}, "  # noqa: E731
                   f"t_on {d['t_on']:.3f}")
    pct = lambda xs: " / ".join(f"{100 * x:.1f}" for x in xs)  # noqa: E731
    lines = [f"# PD coupling search from `{rec['base_policy']}` ({rec['physics']} physics)", "",
             f"CEM over seven gains, {rec['iterations']} iterations x {rec['candidates']} candidates x "
             f"{rec['starts']} training starts (seed {rec['seed']}, x{rec['noise_scale']:g} the paper's stds), "
             f"{rec.get('restarts', 1)} run(s); {rec['seconds']:.0f} s; rollouts: {spent['training']:,} training, "
             f"{spent['validation']:,} validation.", "", f"Shipped gains: {g(rec['gains'])}."]
    val = rec.get("validation")
    if val:
        lv = ", ".join(f"x{x:g}" for x in val["levels"])
        lines += ["", f"## Convergence: each iteration's mean on {val['num']} validation starts (seed {val['seed']}) "
                  f"per level ({lv}), success %", "", "| iteration | " + " | ".join(
                      f"run {i}" for i in range(len(rec["runs"]))) + " |", "|---" * (1 + len(rec["runs"])) + "|"]
        for it in range(rec["iterations"]):
            lines.append(f"| {it + 1} | " + " | ".join(pct(r["history"][it]["validation_success"])
                                                      for r in rec["runs"]) + " |")
        lines += ["", "Final means: " + "; ".join(f"run {i}: {g(r['gains'])}" for i, r in enumerate(rec["runs"])),
                  "", "## The local grid around the best run's final mean, and the plain two-gain grid", "",
                  "| point | gains | validation success % |", "|---|---|---|"]
        lines += [f"| grid {i} | {g(r['gains'])} | {pct(r['validation_success'])} |" for i, r in enumerate(rec["grid"])]
        c = rec["choice"]
        lines += ["", f"Choice: {c['source']} ({pct(c['validation_success'])} %)."]
        if "margin" in c:
            lines[-1] += (f" The best candidate ({c['best']}, {pct(c['best_validation_success'])} %) against the "
                          f"incumbent ({pct(c['incumbent_validation_success'])} %): "
                          f"{100 * c['margin']:+.2f} points, paired std error {100 * c['paired_se']:.2f}; a candidate "
                          f"replaces the incumbent beyond {MARGIN_SE:g} std errors.")
        if "incumbent" in c:
            lines[-1] += f" The incumbent: {c['incumbent']}."
        for e in rec.get("earlier_choices", []):
            lines += ["", f"Earlier, from the first {e['restarts']} runs: {e['choice']['source']} "
                      f"({pct(e['choice']['validation_success'])} %), {g(e['gains'])}."]
    text = "\n".join(lines) + "\n"
    runfolder.write_text(os.path.join(out, "report.md"), text)
    return text


def retune_into(out: str, policy: str, task: dict, *, quick: bool = False, backend: str = physics.DEFAULT, log=print,
                command=None) -> dict:
    """The PD coupling retuned under ``task`` (dotted ``task.*`` changes: a perception, an uncertain model): the
    shipped tuned PD's search (:data:`SEARCH`; :data:`SEARCH_QUICK` sizes with ``quick``) by :func:`search_into`
    into ``out``, every rollout under ``task``, the nominal tuned PD (:data:`mjx_ballcup.config.TUNED_PD`) its
    incumbent. Returns the record (a rerun returns it without searching)."""
    from mjx_ballcup import build

    incumbent = as_dict(PDGains(**build.tuned_pd_gains()))
    return search_into(out, policy, **(SEARCH | (SEARCH_QUICK if quick else {})), incumbent=incumbent,
                       backend=backend, log=log, command=command, task=task)

