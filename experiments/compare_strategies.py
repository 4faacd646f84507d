"""PoWER against the other policy-search methods on the same compiled Ball-in-a-Cup phase (b), equal budgets.

Every method learns the perceptual coupling (kappa, delta: 198 gains; w frozen) from the main job's start (phase
(a)'s shipped policy reproduce_a_hand with the tuned PD coupling of mjx_ballcup.config), at the
main job's training noise, with the same samples x starts per iteration and the same number of iterations, so
the same number of trials; each behind the same Strategy interface in the same compiled iteration, all the seeds
of a run as one vmapped program:

  --protocol batched (the main job's: many rollouts per iteration; METHODS) or few (8 rollouts per iteration on one
          start, 120 iterations, the same 960 trials; PoWER with importance sampling over the history; METHODS_FEW),
          one protocol and one set of phase-(b) sizes per --out (phase_b.json)
  --set   METHOD.FIELD=VALUE replaces one of a method's fixed settings in phase (b)'s table (a variant, e.g.
          power.reuse_history=false power.buffer_size=3: PoWER without importance sampling; METHOD.sigma_scale=X
          multiplies the exploration std of a method that sweeps another hyper-parameter), into its own --out
  tune    each method's main hyper-parameter over a grid (METHODS or METHODS_FEW), --tune-seeds seeds per value
          (seeds 0, 1, ...),
          measured on VALIDATION starts (seed 1000003) at --dev-levels; the value with the best median mean success
          is kept. The grid's values are traced numbers: the grid x the tuning seeds run as ONE vmapped program
          (the hyper-parameter batched with the learner states, phase_run.sweep_in_folder), no recompilation.
          A best value at an edge of the values tried gets the next one beyond it (one grid ratio), up to
          --extend-edges times; the test stage runs again for a method whose choice moved
  test    the chosen value, --seeds seeds (100, 101, ...: never a tuning run), on TEST starts of a fresh seed
          (--test-seed), --test-num per level, with the tuned PD coupling (the start) on the same starts as the
          reference; medians and ranges over seeds, Wilson intervals per seed. A rerun with other test starts
          (--test-num, --test-seed) or more --test-levels measures what test.json lacks on the policies learned
          before (never relearned; a table of other starts is kept under "earlier")
  a       phase (a), the few-rollouts protocol (METHODS_A): from the imitation of a demonstration (--a-demo) at the
          nominal start, --a-samples rollouts per iteration for --a-iterations; each method's hyper-parameter tuned
          in the same way on the tuning seeds (the score: iterations to consistent nominal success, then the last
          nominal log-return), then --seeds test seeds; a.json
  report  comparison.md and learning_curves.png (per method against trials, on the training starts at the
          training noise: the median over seeds of each iteration's samples' success, and the mean policy's
          success pooled over seeds; the tuned PD's test success at that noise as a line); with a.json, phase (a)'s
          section of comparison.md and a_learning_curves.png

The physics is --backend's (default auto: C MuJoCo on the CPU; meta.json records it and a folder of another physics
is refused). Every learning program is a run folder under --out (config.json, meta.json, status.json,
phase_b/metrics.csv with measured seconds per iteration, policies); a rerun skips finished programs and stages
whose output exists.
Tiny sizes for a smoke test:
  python experiments/compare_strategies.py --out runs/cs --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

import numpy as np

from mjx_ballcup import seeds  # noqa: E402  (imports nothing)
from mjx_ballcup.cli import positive_int  # noqa: E402  (no jax: light modules)
from mjx_ballcup.physics import CHOICES, DEFAULT  # noqa: E402

VALIDATION_SEED = seeds.VALIDATION_SEED
TEST_SEED = 20_261_217  # fresh: the robustness study's test seeds were 20261214 and 20261216
BASE_POLICY = "reproduce_a_hand"  # a shipped policy (mjx_ballcup/data/policies/)
TEST_SEED_OFFSET = 100  # learning seeds of the test stage: 100, 101, ... (tuning used 0, 1, ...)

# method -> (fixed settings of its Config, the main hyper-parameter, its grid). "sigma_scale" multiplies the main
# job's exploration std (0, 300, 15) (w, kappa, delta); the others are Config fields, sigma at 1x. Each grid is
# centred on the pilot's choice (results/compare_pilot/, validation starts: five methods chose an edge of its
# grid (0.5, 1, 2), (0.03, 0.1, 0.3) or (5, 20, 80) there) with a factor of 2 (4 for RWR's beta) on either side;
# a choice at an edge is extended: the tune stage tries the grid's next value beyond it (the grid's ratio, once more
# per --extend-edges) until the choice lies inside the values tried; one still at an edge is flagged in the report.
METHODS = {
    "power": (dict(buffer_size=10, reuse_history=False), "sigma_scale", (0.5, 1.0, 2.0)),
    "cem": (dict(elite_fraction=0.1), "sigma_scale", (0.25, 0.5, 1.0)),
    "cmaes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "snes": ({}, "sigma_scale", (0.25, 0.5, 1.0)),
    "pibb": (dict(eliteness=10.0), "sigma_scale", (0.25, 0.5, 1.0)),
    "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.01, 0.03, 0.1)),
    "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.01, 0.03, 0.1)),
    "rwr": (dict(utility="return"), "beta", (20.0, 80.0, 320.0)),
}


# Phase (a), the few-rollouts protocol: from the imitation of a demonstration (--a-demo; default the clear miss, 17 cm,
# as the near miss's 2-5 trials leave nothing to compare), the nominal start, --a-samples rollouts per iteration,
# w searched (sigma_w 5, the main job's phase (a)), the coupling off. PoWER as in the main job's phase (a)
# (importance sampling over the best 10 of the history); RWR on ranks (the nominal returns exp(log R) underflow
# before the first catch, so exp(beta R) carries no signal); CEM's elite the best quarter (2 of 8 samples).
METHODS_A = {
    "power": (dict(buffer_size=10, reuse_history=True), "sigma_scale", (0.5, 1.0, 2.0)),
    "cem": (dict(elite_fraction=0.25), "sigma_scale", (0.5, 1.0, 2.0)),
    "cmaes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "snes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "pibb": (dict(eliteness=10.0), "sigma_scale", (0.5, 1.0, 2.0)),
    "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.03, 0.1, 0.3)),
    "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.03, 0.1, 0.3)),
    "rwr": (dict(utility="rank"), "beta", (5.0, 20.0, 80.0)),
}
# Phase (b) in the few-rollouts protocol (--protocol few): --samples 8 rollouts per iteration on one start each
# (conditions 1: the 8 samples share the iteration's start), 120 iterations, the same 960 trials as the batched
# protocol's 24 x 4 x 10. PoWER as in the paper (importance sampling over the best 10 of the whole history: with 8
# rollouts an iteration's own are too few); CEM's elite the best quarter (2 of 8), as in phase (a); each grid centred
# on the batched protocol's choice (results/compare/tune.json) with the same ratios. RWR's exploration std
# x0.0625 (sigma_scale, fixed; its beta swept): chosen on validation starts over x1, x0.125, ..., x0.0078125 and the
# EM std refit (results/compare_few_rwr_std/*/tune.json, docs/strategies.md); at x1 its mean random-walks away.
METHODS_FEW = {
    "power": (dict(buffer_size=10, reuse_history=True), "sigma_scale", (0.5, 1.0, 2.0)),
    "cem": (dict(elite_fraction=0.25), "sigma_scale", (0.25, 0.5, 1.0)),
    "cmaes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "snes": ({}, "sigma_scale", (0.5, 1.0, 2.0)),
    "pibb": (dict(eliteness=10.0), "sigma_scale", (0.25, 0.5, 1.0)),
    "reinforce": (dict(optimizer="adam", utility="rank"), "learning_rate", (0.01, 0.03, 0.1)),
    "enac": (dict(optimizer="adam", utility="rank", ridge=0.1), "learning_rate", (0.01, 0.03, 0.1)),
    "rwr": (dict(utility="return", sigma_scale=0.0625), "beta", (320.0, 1280.0, 5120.0)),
}
# phase (b)'s protocols: the method table and the sizes --iterations, --samples, --conditions default to (None: the
# main job's phase (b))
PROTOCOLS = {"batched": (METHODS, dict(iterations=None, samples=None, conditions=None)),
             "few": (METHODS_FEW, dict(iterations=120, samples=8, conditions=1))}
DEMOS = {"far": "demonstration_far.npz", "near": None}  # None: the shipped demonstration (the package's default)
STAGES = ("tune", "test", "a", "report")


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/compare")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES),
                   help="tune and test: phase (b); a: phase (a), tuned and tested; report: both")
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    p.add_argument("--protocol", choices=list(PROTOCOLS), default="batched",
                   help="phase (b)'s protocol: batched (the main job's: many rollouts per iteration) or few (8 per "
                   "iteration, 120 iterations, importance sampling for PoWER: METHODS_FEW); a folder holds one")
    p.add_argument("--set", dest="set_items", action="append", default=[], metavar="METHOD.FIELD=VALUE",
                   help="phase (b): replace one of a method's fixed settings in the protocol's table, e.g. "
                   "power.reuse_history=false (repeatable; the value read as JSON, else as a string; a folder holds "
                   "one set: phase_b.json)")
    p.add_argument("--backend", choices=CHOICES, default=DEFAULT, help="physics (auto: C MuJoCo on the CPU)")
    p.add_argument("--base-policy", default=BASE_POLICY)
    p.add_argument("--iterations", type=positive_int, default=None, help="default: the main job's phase (b)")
    p.add_argument("--samples", type=positive_int, default=None, help="samples per iteration (default: the main job's)")
    p.add_argument("--conditions", type=positive_int, default=None, help="starts per sample (default: the main job's)")
    p.add_argument("--tune-seeds", type=positive_int, default=2)
    p.add_argument("--extend-edges", type=int, default=2, help="values tried beyond a grid's edge while the choice "
                   "lies at an edge of those tried (per method; 0: the grid only)")
    p.add_argument("--seeds", type=positive_int, default=10)
    p.add_argument("--dev-num", type=positive_int, default=200)
    p.add_argument("--dev-levels", type=float, nargs="+", default=[3.0, 4.0, 5.0])
    p.add_argument("--test-seed", type=int, default=TEST_SEED)
    p.add_argument("--test-num", type=positive_int, default=1000)
    p.add_argument("--test-levels", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0, 5.0])
    p.add_argument("--a-demo", choices=list(DEMOS), default="far", help="phase (a)'s demonstration")
    p.add_argument("--a-samples", type=positive_int, default=8, help="phase (a): rollouts per iteration")
    p.add_argument("--a-iterations", type=positive_int, default=30, help="phase (a): iterations (the budget: "
                   "--a-samples x --a-iterations trials)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    args.settings = {}  # main() reads --set into {method: {field: value}} (parse_settings)
    if args.extend_edges < 0:
        p.error(f"--extend-edges must be >= 0, got {args.extend_edges}")
    if any(not v >= 0 for v in args.dev_levels + args.test_levels):
        p.error("noise levels must be >= 0")
    for k, v in PROTOCOLS[args.protocol][1].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.quick:
        args.iterations, args.samples, args.conditions = 1, 2, 2
        args.tune_seeds, args.seeds, args.dev_num, args.test_num = 1, 2, 4, 4
        args.dev_levels, args.test_levels = [3.0], [3.0]
        args.a_samples, args.a_iterations = 2, 2
    return args


def table_b(args) -> dict:
    """Phase (b)'s method table of ``args.protocol`` (METHODS or METHODS_FEW)."""
    return PROTOCOLS[args.protocol][0]


def fixed_b(args, method: str) -> dict:
    """``method``'s fixed phase-(b) settings: the protocol's table entry with this run's --set items over it."""
    return dict(table_b(args)[method][0]) | args.settings.get(method, {})


def parse_settings(items: list[str], table: dict) -> dict:
    """``--set METHOD.FIELD=VALUE`` items -> {method: {field: value}}, each checked against the method's Config
    (a field it has, not the swept hyper-parameter; the value read as JSON, else as a string)."""
    import json

    from mjx_ballcup import strategies

    out: dict = {}
    for item in items:
        key, eq, raw = item.partition("=")
        method, dot, field = key.partition(".")
        if not (eq and dot and method and field):
            raise ValueError(f"--set {item!r}: expected METHOD.FIELD=VALUE, e.g. power.reuse_history=false")
        if method not in table:
            raise ValueError(f"--set {item!r}: unknown method {method!r} (one of {', '.join(table)})")
        fields = {f.name for f in dataclasses.fields(strategies.config_class(method))} - {"sigma"} | {"sigma_scale"}
        if field not in fields or field == table[method][1]:
            raise ValueError(f"--set {item!r}: {method} has no fixed setting {field!r} (its settings: "
                             f"{', '.join(sorted(fields - {table[method][1]}))}; {table[method][1]} is swept)")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if field == "sigma_scale" and not (isinstance(value, (int, float)) and not isinstance(value, bool)
                                           and 0 < value < math.inf):
            raise ValueError(f"--set {item!r}: sigma_scale must be a positive finite number, got {raw!r}")
        out.setdefault(method, {})[field] = value
    for method, kw in out.items():  # a value the method's Config refuses is named here, before anything runs
        fixed = {k: v for k, v in (table[method][0] | kw).items() if k != "sigma_scale"}
        try:
            strategies.config_class(method)(**fixed)
        except (TypeError, ValueError) as e:
            raise ValueError(f"--set {method}: {kw} refused: {e}") from None
    return out


def beyond_edge(scores: dict, grid) -> float | None:
    """The next value to try for a method whose tried values (value -> validation score) have their best at an edge:
    one grid step (the geometric grid's ratio) beyond that edge, or None when the best lies inside the values tried
    (the first value tried wins a tie, as in the choice)."""
    tried = sorted(scores)
    best = max(scores, key=lambda v: (scores[v], -list(scores).index(v)))
    if len(tried) < 2 or tried[0] < best < tried[-1]:
        return None
    ratio = grid[1] / grid[0]
    return float(best * ratio) if best == tried[-1] else float(best / ratio)


def test_levels_to_measure(entry: dict | None, args) -> list[float]:
    """The test levels an entry of test.json lacks on the requested starts (--test-seed, --test-num): all of them when
    it was measured on other starts (or not at all), else those not measured yet."""
    if entry is None or (entry.get("seed"), entry.get("num")) != (args.test_seed, args.test_num):
        return list(args.test_levels)
    have = {float(k) for k in entry["table"]}
    return [v for v in args.test_levels if float(v) not in have]


def merge_test(entry: dict | None, rows: list[dict], args, learned: dict) -> dict:
    """The test.json entry with the new rows: added to it when they are on its starts; otherwise a new entry, the
    old one's table (another seed or number of starts) kept under "earlier" so nothing measured is lost."""
    from mjx_ballcup import stats

    same = entry is not None and (entry.get("seed"), entry.get("num")) == (args.test_seed, args.test_num)
    if same:
        added = sorted({float(r["noise_scale"]) for r in rows})
        new = dict(entry) | dict(added=entry.get("added", []) + [added],  # the levels added and their seconds
                                 added_s=entry.get("added_s", []) + [learned.get("eval_s")])
        rows = entry.get("rows", []) + rows
    else:
        new = dict(learned)
        if entry is not None:
            earlier = entry.get("earlier", []) + [{k: entry[k] for k in ("seed", "num", "table") if k in entry}]
            new["earlier"] = earlier
            new |= {k: entry[k] for k in ("learn_s", "seconds") if k in entry and k not in new}
    rows = sorted(rows, key=lambda r: (r["noise_scale"], r["policy"]))
    return new | dict(table=stats.seed_table(rows), rows=rows, seed=args.test_seed, num=args.test_num)


def phase_config(base_cfg, method: str, value: float, args, seeds: int, phase: str = "b"):
    """Phase ``phase``'s PhaseConfig for ``method`` at hyper-parameter ``value``: the main job's phase with this
    comparison's sizes (phase (b): --iterations, --samples, --conditions; phase (a): --a-iterations, --a-samples)."""
    from mjx_ballcup import phase_run, strategies

    ref = getattr(base_cfg, f"phase_{phase}")
    settings, hp, _ = (table_b(args) if phase == "b" else METHODS_A)[method]
    sigma = tuple(float(s) for s in ref.strategy.sigma)
    kw = fixed_b(args, method) if phase == "b" else dict(settings)
    scale = kw.pop("sigma_scale", 1.0)  # --set METHOD.sigma_scale: a fixed std for a method that sweeps another
    sigma = tuple(scale * s for s in sigma)
    if hp == "sigma_scale":
        sigma = tuple(value * s for s in sigma)
    else:
        kw[hp] = value
    if phase == "b":
        sizes = dict(iterations=args.iterations or ref.iterations, samples=args.samples or ref.samples,
                     conditions=args.conditions or ref.conditions)
    else:
        sizes = dict(iterations=args.a_iterations, samples=args.a_samples, conditions=1)
    phase_cfg = dataclasses.replace(ref, **sizes, strategy=strategies.config_class(method)(sigma=sigma, **kw))
    return dataclasses.replace(phase_cfg, chunk_size=phase_run.chunk_for(
        phase_cfg.samples * phase_cfg.conditions + phase_cfg.conditions, seeds))


def hold_phase_b(out: str, args) -> dict:
    """The folder's phase-(b) protocol and sizes (phase_b.json), written by its first tune or test run; a run of
    another protocol or other sizes is refused (its tune.json and test folders would mix two budgets), and so is one
    whose method table gives a method other fixed settings (METHODS_FEW edited since, or other --set items)."""
    from mjx_ballcup import runfolder

    sizes = dict(protocol=args.protocol, iterations=args.iterations, samples=args.samples, conditions=args.conditions)
    if args.settings:  # only where given: the folders written before --set existed hold the table's own settings
        sizes["settings"] = args.settings
    table = {m: fixed_b(args, m) for m in args.methods}  # this run's methods
    path = os.path.join(out, "phase_b.json")
    held = runfolder.read_json(path, None)
    if held is not None:
        if {k: v for k, v in held.items() if k != "table"} != sizes:
            raise SystemExit(f"{out} holds phase (b) runs of {held}, this run asks for {sizes}: give those flags "
                             "(--protocol, --iterations, --samples, --conditions, --set) or another --out")
        # a method first run here before phase_b.json held the table adopts this one (meta.json has the run's)
        moved = {m: (held["table"][m], kw) for m, kw in table.items() if held.get("table", {}).get(m, kw) != kw}
        if moved:
            raise SystemExit(f"{out} holds phase (b) runs with other fixed settings: "
                             + "; ".join(f"{m} {a} there, {b} now" for m, (a, b) in moved.items())
                             + ": another --out (or remove that method's entries from tune.json and test.json)")
    table = ((held or {}).get("table") or {}) | table
    runfolder.write_json(path, sizes | dict(table=table))
    return sizes


def a_score(consistent: list, final_log_return: list, budget_iterations: int) -> list:
    """Phase (a)'s validation score of a hyper-parameter value, higher better, compared in order: minus the median
    over seeds of the iterations to consistent nominal success (a seed never consistent counts as the budget + 1),
    then the median of the final policy's nominal log-return (which separates values none of whose seeds got
    there: the return exp(log R) underflows before a catch)."""
    its = [budget_iterations + 1 if c is None else c for c in consistent]
    return [-float(np.median(its)), float(np.median(final_log_return))]


def main(argv=None):
    args = parse(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    try:  # after the host devices: it reads the strategies' configs (jax)
        args.settings = parse_settings(args.set_items, table_b(args))
    except ValueError as e:
        raise SystemExit(f"compare_strategies.py: error: {e}") from None
    from mjx_ballcup import build, coupling, evaluation, phase_run, physics, policyfile, provenance, runfolder, stats
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import demonstration as demo_lib

    out = args.out
    os.makedirs(out, exist_ok=True)
    backend = physics.resolve(args.backend)
    provenance.record_invocation(out, args.stages, physics=backend, args=vars(args), methods={
        k: dict(settings=v[0], hp=v[1], grid=v[2]) for k, v in table_b(args).items()}, methods_a={
        k: dict(settings=v[0], hp=v[1], grid=v[2]) for k, v in METHODS_A.items()})
    say = lambda msg: print(msg, flush=True)  # noqa: E731
    base_cfg = config_lib.override(config_lib.default_config(), {"task.backend": backend})
    for k in ("iterations", "samples", "conditions"):  # the main job's phase (b) where neither flag nor protocol says
        if getattr(args, k) is None:
            setattr(args, k, getattr(base_cfg.phase_b, k))
    env = build.load_env(base_cfg)
    coupled, params_a, _ = policyfile.load_policy(args.base_policy)
    prim = params_a.primitive
    start = coupling.hand_tuned(coupled, prim, params_a.weights.w, **build.hand_gains(base_cfg))  # tuned PD
    tuned_pd = coupling.PolicyParams(start, prim)
    demo_path = DEMOS[args.a_demo] and os.path.join(os.path.dirname(demo_lib.__file__), "data", DEMOS[args.a_demo])
    a_cfg = config_lib.override(base_cfg, {"task.demonstration": demo_path})
    a_coupled = build.coupled_config(a_cfg)
    a_weights, a_prim = build.imitate(a_coupled, demo_lib.load(demo_path))

    # phase -> (base config, method table, coupled config, start weights, primitive)
    methods_b = table_b(args)
    setup = {"a": (a_cfg, METHODS_A, a_coupled, a_weights, a_prim), "b": (base_cfg, methods_b, coupled, start, prim)}
    if {"tune", "test"} & set(args.stages):
        hold_phase_b(out, args)

    def program(tag, method, values, seeds, first):
        """The run folder, config, phase configs of ``values`` and log of a program of ``tag`` (a_tune, a_test:
        phase (a) from the demonstration's imitation; tune, test: phase (b))."""
        phase = "a" if tag.startswith("a_") else "b"
        cfg0, table_, *task = setup[phase]
        runs = len(values) * seeds
        phases = [phase_config(cfg0, method, v, args, runs, phase=phase) for v in values]
        cfg = dataclasses.replace(cfg0, seeds=seeds, seed=first, **{f"phase_{phase}": phases[0]})
        folder = os.path.join(out, tag, method, "+".join(f"{v:g}" for v in values))
        what = f"{tag} {method} {table_[method][1]}=" + ",".join(f"{v:g}" for v in values)
        return folder, cfg, phase, phases, task, lambda m: say(f"{what}: {m}")

    def learn(tag, method, value, seeds, finished=False):
        """A test run: all seeds as one vmapped program, seeds from TEST_SEED_OFFSET on (none repeats a tuning run).
        ``finished``: the program must be in its folder already (read back, never relearned)."""
        folder, cfg, phase, _, task, log = program(tag, method, [value], seeds, TEST_SEED_OFFSET)
        if finished and not phase_run.is_finished_folder(folder, cfg):
            raise SystemExit(f"{folder} holds no finished run of this program (its config.json differs from this "
                             "run's flags: --iterations, --samples, --conditions, --seeds): new test starts are "
                             "measured on the policies tested before, so give the flags of that run")
        return phase_run.run_in_folder(folder, cfg, phase, env, *task, log=log)

    def sweep(tag, method, values, seeds):
        """The tuning runs: every value of ``values`` x ``seeds`` seeds (0, 1, ...) as ONE vmapped program (the
        hyper-parameter batched with the states; phase_run.sweep_in_folder), a folder named by the values; per value
        a PhaseResult, as its own program of ``seeds`` seeds would give it (tests/test_faults.py)."""
        folder, cfg, phase, phases, task, log = program(tag, method, values, seeds, 0)
        return phase_run.sweep_in_folder(folder, cfg, phase, phases, env, *task, log=log)

    def success(params_list, levels, num, seed):
        return evaluation.success_by_level(env, coupled, base_cfg.rollout, params_list, levels, num, seed,
                                           backend=backend)

    table = stats.seed_table

    # ------------------------------------------------------------------------------------------------- tune
    tune_path = os.path.join(out, "tune.json")
    tune = runfolder.read_json(tune_path, {}) or {}

    def tune_values(method, values, extension=False):
        values = [v for v in values if f"{method}/{v:g}" not in tune]
        if not values:
            return
        _, hp, _ = methods_b[method]
        for value, res in zip(values, sweep("tune", method, values, args.tune_seeds), strict=True):
            t = table(success(res.all_params, args.dev_levels, args.dev_num, VALIDATION_SEED))
            score = float(np.median([np.mean([t[lvl]["per_seed"][i] for lvl in args.dev_levels])
                                     for i in range(args.tune_seeds)]))
            tune[f"{method}/{value:g}"] = dict(
                method=method, hp=hp, value=value, validation=t, score=score, extension=extension,
                trials=res.info["trials"], seeds=args.tune_seeds, wall_s=res.info["wall_s"],
                compile_s=res.info["compile_s"], program_values=len(values))
            runfolder.write_json(tune_path, tune)
            say(f"{method} {hp}={value:g}{' (beyond the grid)' if extension else ''}: validation " + ", ".join(
                f"{k:g}x {100 * v['median']:.1f} %" for k, v in t.items()) + f" (score {100 * score:.1f})")

    def scores(method):
        return {v["value"]: v["score"] for v in tune.values() if v["method"] == method}

    if "tune" in args.stages:
        for method in args.methods:
            grid = methods_b[method][2]
            tune_values(method, grid)  # the grid as one program
            for _ in range(args.extend_edges):
                value = beyond_edge(scores(method), grid)
                if value is None:
                    break
                tune_values(method, [value], extension=True)

    def chosen(method):
        cands = [v for v in tune.values() if v["method"] == method]
        if not cands:
            raise SystemExit(f"{tune_path} has no tuning result for {method}: run the tune stage first")
        return max(cands, key=lambda v: v["score"])  # the first of the grid on ties

    # ------------------------------------------------------------------------------------------------- test
    test_path = os.path.join(out, "test.json")
    test = runfolder.read_json(test_path, {}) or {}
    if "test" in args.stages:
        pd_entry = test.get("tuned_pd")
        todo = test_levels_to_measure(pd_entry, args)
        if todo:
            rows = success([tuned_pd], todo, args.test_num, args.test_seed)
            test["tuned_pd"] = merge_test(pd_entry, rows, args, dict())
            runfolder.write_json(test_path, test)
        for method in args.methods:
            best = chosen(method)
            entry = test.get(method)
            if entry is not None and entry["value"] != best["value"]:
                say(f"{method}: the choice moved from {entry['value']:g} to {best['value']:g} (grid extended):"
                    " testing it again")
                entry = None
            todo = test_levels_to_measure(entry, args)
            if not todo:
                continue
            if entry is not None:
                say(f"{method}: measuring {', '.join(f'{v:g}x' for v in todo)} on {args.test_num} starts of seed "
                    f"{args.test_seed} (the learned policies read back)")
            t0 = time.perf_counter()
            res = learn("test", method, best["value"], args.seeds, finished=entry is not None)
            learn_s = time.perf_counter() - t0
            rows = success(res.all_params, todo, args.test_num, args.test_seed)
            learned = dict(hp=best["hp"], value=best["value"], trials=res.info["trials"], seeds=args.seeds,
                           wall_s=res.info["wall_s"], compile_s=res.info["compile_s"])
            if entry is None:
                learned |= dict(learn_s=learn_s, seconds=time.perf_counter() - t0)
            else:
                learned |= dict(eval_s=time.perf_counter() - t0)  # the policies read back, then evaluated
            test[method] = merge_test(entry, rows, args, learned)
            runfolder.write_json(test_path, test)
            say(f"{method} (test, {best['hp']}={best['value']:g}): " + ", ".join(
                f"{k:g}x {100 * v['median']:.1f} %" for k, v in test[method]["table"].items()))

    # ------------------------------------------------------------------------------------------------- phase (a)
    a_path = os.path.join(out, "a.json")
    a_res = runfolder.read_json(a_path, {}) or {}
    a_res.setdefault("tune", {})
    a_res.setdefault("test", {})

    def a_record(res, seeds):
        """Per seed: iterations to the first and to consistent nominal success of the mean policy; the final
        policy's nominal log-return (one rollout: the start is the nominal one; log R, as R underflows before a
        catch)."""
        n_it = args.a_iterations
        succ = np.asarray(res.metrics["mean_policy_success"]).reshape(n_it, -1).T  # (seeds, iterations)
        per = [stats.first_and_consistent(r) for r in succ]
        log_ret = [float(build.nominal_rollout(env, a_coupled, p, base_cfg.rollout, backend=backend)[1].log_ret)
                   for p in res.all_params]
        return dict(first=[f for f, _ in per], consistent=[c for _, c in per], final_log_return=log_ret,
                    final_success=succ[:, -1].tolist(), trials_per_iteration=args.a_samples, iterations=n_it,
                    seeds=seeds, wall_s=res.info["wall_s"], compile_s=res.info["compile_s"])

    def a_tune_values(method, values, extension=False):
        values = [v for v in values if f"{method}/{v:g}" not in a_res["tune"]]
        if not values:
            return
        for value, res in zip(values, sweep("a_tune", method, values, args.tune_seeds), strict=True):
            rec = a_record(res, args.tune_seeds)
            rec |= dict(method=method, hp=METHODS_A[method][1], value=value, extension=extension,
                        score=a_score(rec["consistent"], rec["final_log_return"], args.a_iterations),
                        program_values=len(values))
            a_res["tune"][f"{method}/{value:g}"] = rec
            runfolder.write_json(a_path, a_res)
            say(f"phase (a) {method} {rec['hp']}={value:g}{' (beyond the grid)' if extension else ''}: iterations "
                f"to consistent success {rec['consistent']} (score {rec['score']})")

    if "a" in args.stages:
        sizes = dict(demo=args.a_demo, samples=args.a_samples, iterations=args.a_iterations)
        if a_res.get("sizes", sizes) != sizes:
            raise SystemExit(f"{a_path} holds phase (a) runs of {a_res['sizes']}, this run asks for {sizes}: give "
                             "those flags (--a-demo, --a-samples, --a-iterations) or another --out")
        a_res["sizes"] = sizes
        for method in args.methods:
            grid = METHODS_A[method][2]
            a_tune_values(method, grid)
            for _ in range(args.extend_edges):
                sc = {v["value"]: v["score"] for v in a_res["tune"].values() if v["method"] == method}
                value = beyond_edge(sc, grid)
                if value is None:
                    break
                a_tune_values(method, [value], extension=True)
            best = max((v for v in a_res["tune"].values() if v["method"] == method), key=lambda v: v["score"])
            if a_res["test"].get(method, {}).get("value") == best["value"]:
                continue
            t0 = time.perf_counter()
            rec = a_record(learn("a_test", method, best["value"], args.seeds), args.seeds)
            a_res["test"][method] = rec | dict(hp=best["hp"], value=best["value"], seconds=time.perf_counter() - t0)
            runfolder.write_json(a_path, a_res)
            say(f"phase (a) {method} (test, {best['hp']}={best['value']:g}): trials to consistent success "
                + str([None if c is None else c * args.a_samples for c in rec["consistent"]]))

    if "report" in args.stages:
        report(out, args, tune, test, base_cfg.phase_b.noise_scale)
        if a_res["test"]:
            if "tuned_pd" not in a_res:  # phase (a)'s reference: the imitation, the coupling off and the tuned PD
                a_res["tuned_pd"] = {}
                gains = build.hand_gains(base_cfg)
                for which in ("none", "hand"):
                    w = coupling.PolicyParams(build.coupling_variant(a_coupled, a_prim, a_weights, which, **gains),
                                              a_prim)
                    _, sig = build.nominal_rollout(env, a_coupled, w, base_cfg.rollout, backend=backend)
                    a_res["tuned_pd"][which] = dict(success=bool(sig.success), log_return=float(sig.log_ret))
                runfolder.write_json(a_path, a_res)
            report_a(out, a_res)
    return 0


def report(out, args, tune, test, train_noise: float):
    """comparison.md and learning_curves.png from tune.json, test.json and the test runs' metrics.csv."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in table_b(args) if m in test]

    def by_level(tbl):  # a table by noise level: float keys, whether it was read back from JSON ("4.0") or not
        return {float(k): v for k, v in tbl.items()}
    from mjx_ballcup import report as report_lib
    from mjx_ballcup import runfolder, stats

    meta = runfolder.read_json(os.path.join(out, "meta.json"), {}) or {}
    protocol = {"batched": "the batched protocol: many rollouts per iteration",
                "few": "the few-rollouts protocol: importance sampling for PoWER (METHODS_FEW)"}[args.protocol]
    lines = [f"# Policy-search methods on Ball-in-a-Cup phase (b), equal budgets ({protocol})", "",
             f"Phase (b): {args.iterations} iterations x {args.samples} samples x {args.conditions} starts per "
             "sample." + "".join(f" {m}'s settings replaced (--set): {kw}." for m, kw in args.settings.items()), "",
             f"Machine: {meta.get('processor', '?')}, {meta.get('cpu_count', '?')} cores, "
             f"{len(meta.get('devices', []))} XLA host devices; jax {meta.get('jax', '?')}; physics "
             f"{meta.get('physics', 'mjx (not recorded)')}. Commands, in order (meta.json):", ""]
    lines += [f"    {' '.join(inv.get('command') or [])}" for inv in meta.get("invocations", [])] + [""]
    if methods:
        levels = sorted({lvl for m in methods for lvl in by_level(test[m]["table"])})
        first = test[methods[0]]
        nseeds = first.get("seeds", len(np.atleast_1d(first["wall_s"])))
        lines += [f"Test starts of seed {first['seed']}, {first['num']} per level; median (min, max) over {nseeds} "
                  f"seeds; {first['trials']} trials per seed; hyper-parameter chosen on validation starts (tune.json);"
                  " a choice at an edge of its grid was extended beyond it (--extend-edges); one still at an edge"
                  " of the values tried may be short of its best. "
                  "Learning s: the measured wall-clock of the learning iterations (compile excluded), per seed "
                  "(the seeds ran as one program: its time / seeds); the methods ran one after another with the same "
                  "rollouts, so a drift of the machine's speed shows in this column: a method's own update cost is "
                  "benchmarks/strategy_update.py's. Each seed's rate has its 95 % Wilson interval in test.json "
                  f"(rows' ci95; with {first['num']} starts at most +-"
                  f"{100 * max(stats.wilson_interval(first['num'] // 2, first['num'])[1] - 0.5, 0):.1f} points).",
                  "",
                  "| method | chosen | " + " | ".join(f"{float(lvl):g}x" for lvl in levels)
                  + " | learning s per seed |",
                  "|---|---|" + "---|" * len(levels) + "---|"]
        pd = by_level(test.get("tuned_pd", {}).get("table", {}))
        pd_ci = {float(r["noise_scale"]): r["ci95"] for r in test.get("tuned_pd", {}).get("rows", [])}

        def pd_cell(lvl):
            if lvl not in pd:
                return "-"
            ci = pd_ci.get(lvl)
            return f"{100 * pd[lvl]['median']:.1f}" + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")
        lines.append("| tuned PD (start) [95 % Wilson] | - | " + " | ".join(pd_cell(lvl) for lvl in levels)
                     + " | - |")
        for m in methods:
            t = by_level(test[m]["table"])
            cells = [f"{100 * t[lvl]['median']:.1f} ({100 * t[lvl]['min']:.1f}, {100 * t[lvl]['max']:.1f})"
                     if lvl in t else "-" for lvl in levels]
            if test[m].get("num") != first["num"]:
                cells[-1] += f" ({test[m].get('num')} starts)"
            tried = [v["value"] for v in tune.values() if v["method"] == m] or list(table_b(args)[m][2])
            edge = " (edge of the values tried)" if test[m]["value"] in (min(tried), max(tried)) else ""
            per_seed = np.sum(test[m]["wall_s"]) / test[m].get("seeds", len(np.atleast_1d(test[m]["wall_s"])))
            fixed = fixed_b(args, m).get("sigma_scale")  # a fixed std, not swept
            edge += f", sigma x{fixed:g}" if fixed is not None else ""
            lines.append(f"| {m} | {test[m]['hp']} {test[m]['value']:g}{edge} | " + " | ".join(cells)
                         + f" | {per_seed:.0f} |")
        top = [lvl for lvl in levels[-2:] if all(lvl in by_level(test[m]["table"]) for m in methods)]
        if "power" in methods and top and len(methods) > 1:
            others = [m for m in methods if m != "power"]
            lines += ["", "Each method against PoWER on its per-seed rates: the difference of the medians (points), "
                      "a two-sided permutation test of the difference of the means (exact: every relabelling of "
                      "the two methods' pooled seeds; p < 0.05 says the seeds separate the two, that "
                      f"comparison alone) and Holm's adjustment over all {len(others) * len(top)} comparisons of "
                      "this table (Holm p < 0.05: separated with the family's error below 5 %)", "",
                      "| method | " + " | ".join(f"{lvl:g}x: median diff, p, Holm p" for lvl in top) + " |",
                      "|---|" + "---|" * len(top)]
            diff, pv = {}, {}
            for m in others:
                for lvl in top:
                    a = by_level(test[m]["table"])[lvl]["per_seed"]
                    b = by_level(test["power"]["table"])[lvl]["per_seed"]
                    diff[m, lvl], pv[m, lvl] = 100 * (np.median(a) - np.median(b)), stats.permutation_p(a, b)
            adj = dict(zip(pv, stats.holm(list(pv.values())), strict=True))
            for m in others:
                lines.append(f"| {m} | " + " | ".join(f"{diff[m, lvl]:+.1f}, {report_lib.fmt_p(pv[m, lvl])}, "
                                                      f"{report_lib.fmt_p(adj[m, lvl])}" for lvl in top) + " |")
    if tune:
        lines += ["", "Validation (tune.json): median over seeds of the mean success at "
                  + ", ".join(f"{lvl:g}x" for lvl in args.dev_levels), "",
                  "| method | hp | value | score % |", "|---|---|---|---|"]
        for v in tune.values():
            beyond = " (beyond the grid)" if v.get("extension") else ""
            lines.append(f"| {v['method']} | {v['hp']} | {v['value']:g}{beyond} | {100 * v['score']:.1f} |")
    with open(os.path.join(out, "comparison.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    fig, (ax, ax_m) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    runfolder.archive_metrics(out, "test/*/phase_b/metrics.csv")  # the curves the figure draws, kept in git
    for m in methods:
        rows = runfolder.read_metrics(out, os.path.join("test", m, f"{test[m]['value']:g}", "phase_b", "metrics.csv"))
        if rows is not None:
            samples, mean_pol = {}, {}
            for r in rows:  # one row per iteration and seed (a seed column with seeds > 1)
                samples.setdefault(int(r["trials"]), []).append(float(r["success_rate"]))
                mean_pol.setdefault(int(r["trials"]), []).append(float(r["mean_policy_success"]))
            x = sorted(samples)
            line, = ax.plot(x, [100 * np.median(samples[t]) for t in x], label=m)
            ax_m.plot(x, [100 * np.mean(mean_pol[t]) for t in x], label=m, color=line.get_color())
    pd = by_level(test.get("tuned_pd", {}).get("table", {}))
    for a in (ax, ax_m):
        if train_noise in pd:
            a.axhline(100 * pd[train_noise]["median"], color="k", ls="--", lw=1,
                      label=f"tuned PD ({train_noise:g}x test)")
        a.set_xlabel("trials")
    ax.set_ylabel("success (%)")
    ax.set_title("the iteration's samples (exploring), median over seeds", fontsize=10)
    ax_m.set_title("the mean policy on the iteration's starts, pooled over seeds", fontsize=10)
    ax_m.legend(fontsize=8)
    fig.suptitle(f"Phase (b) at the training noise ({train_noise:g}x)")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "learning_curves.png"), dpi=120)
    plt.close(fig)
    print(f"wrote {out}/comparison.md and learning_curves.png", flush=True)


def trials_summary(iterations: list, per_iteration: int, budget: int) -> str:
    """Median (min, max) of trials per seed; a seed that never got there counts as beyond the budget."""
    t = np.array([np.inf if i is None else i * per_iteration for i in iterations], float)

    def fmt(x):
        return f"> {budget}" if np.isinf(x) else f"{x:g}"
    return f"{fmt(np.median(t))} ({fmt(t.min())}, {fmt(t.max())})"


def report_a(out, a_res):
    """Phase (a)'s section of comparison.md and a_learning_curves.png from a.json and the a_test runs' metrics."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_ballcup import report as report_lib
    from mjx_ballcup import runfolder, stats

    sz = a_res["sizes"]
    per_it, n_it = sz["samples"], sz["iterations"]
    budget = per_it * n_it
    methods = [m for m in METHODS_A if m in a_res["test"]]
    first = a_res["test"][methods[0]]
    lines = ["", f"## Phase (a): from the imitation of the {sz['demo']} demonstration, the nominal start", "",
             f"{per_it} rollouts per iteration, {n_it} iterations ({budget} trials per seed), w searched (the "
             "coupling off); hyper-parameter chosen on tuning seeds 0, 1, ... (tune in a.json: the median iterations "
             f"to consistent success, then the last nominal log-return), tested on {first['seeds']} other seeds "
             "(100, ...). Consistent: the mean policy's nominal rollout succeeds at that iteration and every later one "
             "within the budget; a seed that never gets there counts as beyond the budget. Median (min, max) over "
             "seeds; against PoWER: the permutation test of the phase (b) table on the trials to consistent success "
             "(a seed never consistent counted as one iteration beyond the budget), and Holm's adjustment of those p "
             "over the table's comparisons.", "",
             "| method | chosen | trials to consistent success | seeds consistent | trials to the first success | "
             "against PoWER: p, Holm p | learning s per seed |", "|---|---|---|---|---|---|---|"]

    def trials_or_beyond(r):  # per seed; one never consistent counts as one iteration beyond the budget
        return [budget + per_it if c is None else c * per_it for c in r["consistent"]]
    against = [m for m in methods if m != "power"] if "power" in a_res["test"] else []
    pv = {m: stats.permutation_p(trials_or_beyond(a_res["test"][m]), trials_or_beyond(a_res["test"]["power"]))
          for m in against}
    adj = dict(zip(pv, stats.holm(list(pv.values())), strict=True))
    for m in methods:
        r = a_res["test"][m]
        tried = [v["value"] for v in a_res["tune"].values() if v["method"] == m]
        edge = " (edge of the values tried)" if tried and r["value"] in (min(tried), max(tried)) else ""
        ok = sum(c is not None for c in r["consistent"])
        lines.append(f"| {m} | {r['hp']} {r['value']:g}{edge} | {trials_summary(r['consistent'], per_it, budget)} "
                     f"| {ok} of {len(r['consistent'])} | {trials_summary(r['first'], per_it, budget)} | "
                     + (f"{report_lib.fmt_p(pv[m])}, {report_lib.fmt_p(adj[m])}" if m in pv else "-") + " | "
                     f"{np.sum(r['wall_s']) / r['seeds']:.1f} |")
    pp = runfolder.read_json(os.path.join(os.path.dirname(os.path.abspath(out)), "paper_protocol", "a", "table.json"),
                             {}) or {}  # experiments/paper_protocol.py's phase (a) study
    ref = next((g for g in pp.get("phase_a", []) if g["labels"] and g["labels"][0].split()[0] == sz["demo"]), None)
    if ref:
        lines += ["", f"Reference, results/paper_protocol/a (PoWER in the paper's protocol, 1 rollout per "
                  f"iteration, {ref['trials']} trials, the same demonstration): trials to consistent success "
                  f"{trials_summary(ref['consistent'], 1, ref['trials'])} over {len(ref['consistent'])} seeds."]
    pd_ref = a_res.get("tuned_pd")
    if pd_ref:
        def nominal(r):
            return f"{'catches' if r['success'] else 'misses'} (log R {r['log_return']:.4g})"
        lines += ["", f"Reference (a.json's tuned_pd): at the nominal start the imitation {nominal(pd_ref['none'])} "
                  f"with the coupling off and {nominal(pd_ref['hand'])} with the tuned PD coupling of phase (b) (the "
                  "dashed line of a_learning_curves.png)" + ("." if pd_ref["hand"]["success"] else
                                                             ": the PD coupling alone does not make the catch.")]
    lines += ["", "Validation (a.json's tune): iterations to consistent success per tuning seed", "",
              "| method | hp | value | per seed | score |", "|---|---|---|---|---|"]
    for v in a_res["tune"].values():
        beyond = " (beyond the grid)" if v.get("extension") else ""
        lines.append(f"| {v['method']} | {v['hp']} | {v['value']:g}{beyond} | {v['consistent']} | "
                     f"{-v['score'][0]:g} iterations, log-return {v['score'][1]:.4g} |")
    with open(os.path.join(out, "comparison.md"), "a") as f:
        f.write("\n".join(lines) + "\n")
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(12, 4.5))
    runfolder.archive_metrics(out, "a_test/*/phase_a/metrics.csv")
    for m in methods:
        rows = runfolder.read_metrics(out, os.path.join("a_test", m, f"{a_res['test'][m]['value']:g}", "phase_a",
                                                        "metrics.csv"))
        if rows is None:
            continue
        succ, samples = {}, {}
        for r in rows:
            succ.setdefault(int(r["trials"]), []).append(float(r["mean_policy_success"]))
            samples.setdefault(int(r["trials"]), []).append(float(r["success_rate"]))
        x = sorted(succ)
        line, = ax.plot(x, [100 * np.mean(succ[t]) for t in x], label=m)
        ax_r.plot(x, [100 * np.mean(samples[t]) for t in x], label=m, color=line.get_color())
    if pd_ref:
        ax.axhline(100 * pd_ref["hand"]["success"], color="k", ls="--", lw=1,
                   label="tuned PD (imitation, nominal start)")
        ax.legend(fontsize=8)
    ax.set_ylabel("seeds whose mean policy catches the ball (%)")
    ax_r.set_ylabel("the iteration's samples that catch it (%), over seeds")
    for a in (ax, ax_r):
        a.set_xlabel("trials")
    if ax_r.get_legend_handles_labels()[0]:  # a line per method with a metrics.csv
        ax_r.legend(fontsize=8)
    fig.suptitle(f"Phase (a) from the {sz['demo']} demonstration, {per_it} rollouts per iteration")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "a_learning_curves.png"), dpi=120)
    plt.close(fig)
    print(f"wrote phase (a) into {out}/comparison.md and a_learning_curves.png", flush=True)


if __name__ == "__main__":
    sys.exit(main())
