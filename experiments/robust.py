"""Robustness of the learned perceptual coupling against a tuned PD coupling (paper §IV-B, Fig. 6).

The paper's claim is that learning makes the coupling robust: the learned coupling succeeds wherever the
hand-tuned one does, and beyond. This script measures it against a baseline tuned as seriously:

  pd        the PD coupling's seven gains (kp, kd per axis, onset) searched by CEM on training starts of seed
            --pd-seed at --pd-noise x the paper's stds (mjx_ballcup.tuning); saved as policy_tuned_pd.npz
  ablation  PoWER phase (b) from the shipped phase-(a) policy (shipped as reproduce_a_hand: its w and the
            ybar refitted to its nominal catch), one change at a time from the development recipe DEV, --dev-seeds seeds
            each, measured on VALIDATION starts (seed 1000003, the seed development used)
  final     the final recipe FINAL (DEV with the changes that helped on validation), --seeds seeds, one after another
  test      none / default-gain PD / tuned PD / every final seed on TEST starts of a fresh seed (--test-seed),
            --test-num starts per noise level (0x is the nominal start: n = 1); per-seed medians and ranges,
            Wilson intervals; the median seed's policy is shipped as policy_learned.npz. A rerun with more
            --test-levels evaluates the missing levels only and keeps the shipped seed
  paper     the paper-protocol policies of experiments/paper_protocol.py (--paper-protocol: its phase (b) variants
            --paper-variants, every seed at 2,000 trials) on the same test starts, --paper-num per seed and level
  creplay   the tuned PD and the shipped learned policy replayed in C MuJoCo with a converged solver (float64)
            on --creplay-num of the same test starts per level, against MJX on the same starts
  long      the final recipe continued to --long-points iterations (20,160 trials at 84) for --long-seeds seeds, one
            run extended on resume, the policy at each point evaluated on validation starts (learning curves)
  report    report.md, robustness.png, learning_curves.png, long_curves.png from the files above

Every learning program is a run folder under --out (config.json, meta.json, status.json, phase_b/metrics.csv with
measured seconds per iteration, policies); a rerun skips finished programs and stages whose output exists.
Tiny sizes for a smoke test:
  python experiments/robust.py --out runs/rb --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from mjx_ballcup import seeds  # noqa: E402  (imports nothing)
from mjx_ballcup.cli import positive_int  # noqa: E402  (no jax: light module)

VALIDATION_SEED = seeds.VALIDATION_SEED  # held-out starts development compared variants on
TEST_SEED = 20_261_216  # fresh held-out starts, used once for the final tables
# the first final recipe was tested on seed 20261214 (its results: ROUND1/); those starts have been seen, so the
# second final recipe was chosen on validation starts only and is tested on TEST_SEED
ROUND1 = "round1"
CURRICULUM_SEED_STRIDE = 1000  # a curriculum's stage k learns with seed s + 1000 k
BASE_POLICY = "reproduce_a_hand"  # a shipped policy (mjx_ballcup/data/policies/)

# the development recipe: phase (b) from the tuned PD, coupling only (w frozen), at the PD search's 4x noise, the
# coupling's exploration std about 10 % of the tuned gains (kappa = kp / (tau^2 (g - x0 + a)) ~ 1000-1400)
DEV = dict(start="tuned", sigma=(0.0, 100.0, 5.0), noise=4.0, samples=15, conditions=16, iterations=15,
            buffer_size=10, reuse_history=False, time_varying=False, adapt_variance=False, sigma_decay=1.0,
            common_starts=True, kernels=11)
# the first final recipe (DEV + sigma_large, 20 iterations; its test table is in docs/robustness.md); the second
# block of the ablation starts from it
FIRST_FINAL = dict(sigma=(0.0, 300.0, 15.0), iterations=20)

# one change at a time from DEV: (name, what changed, overrides)
ABLATION = [
    ("base", "the development recipe", {}),
    ("sigma_large", "coupling exploration 3x larger (sigma_kappa 300, sigma_delta 15)", dict(sigma=(0.0, 300.0, 15.0))),
    ("sigma_xlarge", "coupling exploration 6x larger (sigma_kappa 600, sigma_delta 30)", dict(sigma=(0.0, 600.0, 30.0))),
    ("greedy", "the update over this iteration's best 3 samples, not 10", dict(buffer_size=3)),
    ("with_w", "w learned too (sigma_w 2)", dict(sigma=(2.0, 100.0, 5.0))),
    ("noise_5x", "training noise 5x", dict(noise=5.0)),
    ("start_zero", "start from zero coupling", dict(start="zero")),
    ("start_default", "start from the default PD gains (kp 20, kd 4)", dict(start="default")),
    ("noise_2x", "training noise 2x", dict(noise=2.0)),
    ("sigma_small", "coupling exploration 5x smaller (sigma_kappa 20, sigma_delta 1)", dict(sigma=(0.0, 20.0, 1.0))),
    ("independent_starts", "independent starts per sample (no common random numbers)", dict(common_starts=False)),
    ("starts_4", "4 starts per sample (60 samples: same trials)", dict(conditions=4, samples=60)),
    ("history", "importance sampling over the history (best 10)", dict(reuse_history=True)),
    ("time_varying", "time-varying update", dict(time_varying=True)),
    ("adapt_variance", "variance adaptation", dict(adapt_variance=True)),
    ("noise_1x", "training noise 1x", dict(noise=1.0)),
    ("kernels_3", "3 coupling kernels", dict(kernels=3)),
    ("curriculum", "training noise rising 2x -> 3x -> 4x (a third of the iterations each, each from the last mean)",
     dict(curriculum=(2.0, 3.0, 4.0))),
    # from the first final recipe (sigma_kappa 300, 20 iterations): what settles its noisy last iterate
    ("first_final", "the first final recipe: sigma_kappa 300, sigma_delta 15, 20 iterations", FIRST_FINAL),
    ("first_final_decay", "first final + sigma decay 0.9 per iteration (to 0.12x at the end)",
     FIRST_FINAL | dict(sigma_decay=0.9)),
    ("first_final_starts_4", "first final + 4 starts per sample (60 samples: same trials)",
     FIRST_FINAL | dict(conditions=4, samples=60)),
    ("first_final_decay_starts_4", "first final + sigma decay 0.9 + 4 starts x 60 samples",
     FIRST_FINAL | dict(sigma_decay=0.9, conditions=4, samples=60)),
]



def final_recipe() -> dict:
    """The main job's phase (b) (mjx_ballcup.config.robust_phase_b, chosen on validation: the first final recipe
    with 60 samples x 4 starts per iteration, the ablation's first_final_starts_4) as a recipe."""
    from mjx_ballcup import config as config_lib

    ph = config_lib.robust_phase_b()
    st = ph.strategy
    return DEV | dict(sigma=tuple(st.sigma), noise=ph.noise_scale, samples=ph.samples, conditions=ph.conditions,
                      iterations=ph.iterations, buffer_size=st.buffer_size, reuse_history=st.reuse_history,
                      time_varying=st.time_varying, adapt_variance=st.adapt_variance, sigma_decay=st.sigma_decay,
                      common_starts=ph.common_starts)


STAGES = ("pd", "ablation", "final", "test", "paper", "creplay", "long", "report")
# the test table's noise levels: 0, 0.5, ..., 5 x the paper's stds, then 6x and 8x (twice the 4x training noise: the
# paper's "double the standard deviations seen in the reinforcement learning process")
TEST_LEVELS = [0.5 * k for k in range(11)] + [6.0, 8.0]
PAPER_PROTOCOL = "results/paper_protocol"  # experiments/paper_protocol.py's folder (its b stage's run folders)
PHYSICS_NAMES = {"c": "C MuJoCo", "mjx": "MJX"}


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/robust")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--base-policy", default=BASE_POLICY, help="phase (a)'s policy with the refitted ybar")
    p.add_argument("--pd-seed", type=int, default=11, help="training starts of the PD search")
    p.add_argument("--pd-noise", type=float, default=4.0)
    p.add_argument("--pd-iterations", type=positive_int, default=8)
    p.add_argument("--pd-candidates", type=positive_int, default=24)
    p.add_argument("--pd-starts", type=positive_int, default=96)
    p.add_argument("--seeds", type=positive_int, default=10, help="seeds of the final recipe")
    p.add_argument("--iterations", type=positive_int, default=None, help="final recipe's iterations (default FINAL's)")
    p.add_argument("--dev-seeds", type=positive_int, default=2, help="seeds per ablation variant")
    p.add_argument("--dev-iterations", type=positive_int, default=None, help="iterations per ablation variant "
                   "(default 15; --quick: 1)")
    p.add_argument("--ablation", nargs="*", default=None, help="names of the ablation variants to run (default all)")
    p.add_argument("--dev-num", type=positive_int, default=200, help="validation starts per level and seed")
    p.add_argument("--dev-levels", type=float, nargs="+", default=[3.0, 4.0, 5.0])
    p.add_argument("--test-seed", type=int, default=TEST_SEED)
    p.add_argument("--test-num", type=positive_int, default=None, help="test starts per level (1000; --quick: 4)")
    p.add_argument("--test-levels", type=float, nargs="+", default=None,
                   help="default 0, 0.5, ..., 5, 6, 8 (--quick: 0 and 3)")
    p.add_argument("--paper-protocol", default=PAPER_PROTOCOL, help="experiments/paper_protocol.py's --out")
    p.add_argument("--paper-variants", nargs="+", default=["paper", "sigma_300"],
                   help="its phase (b) variants to test (b_NAME/phase_b/policy*.npz)")
    p.add_argument("--paper-num", type=positive_int, default=200, help="test starts per level and paper-protocol seed")
    p.add_argument("--creplay-num", type=positive_int, default=1000, help="C MuJoCo replay: test starts per level")
    p.add_argument("--creplay-levels", type=float, nargs="+", default=[3.0, 4.0, 5.0])
    p.add_argument("--long-seeds", type=positive_int, default=3, help="seeds of the long learning curves")
    p.add_argument("--long-points", type=positive_int, nargs="+", default=[5, 10, 20, 40, 84],
                   help="iterations at which the long runs are evaluated (84 x 240 = 20,160 trials)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = p.parse_args(argv)
    if args.quick:
        args.pd_iterations, args.pd_candidates, args.pd_starts = 1, 4, 4
        args.seeds, args.iterations, args.dev_seeds = 2, 1, 2
        args.dev_iterations = args.dev_iterations or 1
        args.ablation = ["base", "start_zero"] if args.ablation is None else args.ablation
        args.dev_num, args.dev_levels, args.paper_num = 4, [3.0], 4
        args.test_num, args.test_levels = args.test_num or 4, args.test_levels or [0.0, 3.0]
        args.creplay_num, args.creplay_levels = 2, [3.0]
        args.long_seeds, args.long_points = 1, [1, 2]
    args.dev_iterations = args.dev_iterations or DEV["iterations"]
    args.test_num, args.test_levels = args.test_num or 1000, args.test_levels or TEST_LEVELS
    return args


def curriculum_stages(recipe: dict, iterations: int) -> list[tuple[float, int]]:
    """(training noise, iterations) of each consecutive program of a recipe: one at its noise, or with a
    ``curriculum`` (rising noise levels) the iterations split as evenly as they go, the later stages longer."""
    levels = tuple(recipe.get("curriculum") or (recipe["noise"],))
    if iterations < len(levels):
        raise SystemExit(f"a curriculum of {len(levels)} noise levels needs at least {len(levels)} iterations, "
                         f"got {iterations}")
    base, extra = divmod(iterations, len(levels))
    return [(float(lv), base + (k >= len(levels) - extra)) for k, lv in enumerate(levels)]


def recipe_config(base_cfg, recipe: dict, seeds: int, iterations: int):
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import phase_run
    from mjx_ballcup.strategies import power

    phase = config_lib.PhaseConfig(
        iterations=iterations, samples=recipe["samples"], conditions=recipe["conditions"],
        noise_scale=recipe["noise"], common_starts=recipe["common_starts"],
        strategy=power.Config(sigma=tuple(recipe["sigma"]), buffer_size=recipe["buffer_size"],
                              reuse_history=recipe["reuse_history"],
                              time_varying=recipe["time_varying"], adapt_variance=recipe["adapt_variance"],
                              sigma_decay=recipe["sigma_decay"]))
    batch = phase.samples * phase.conditions + phase.conditions
    phase = dataclasses.replace(phase, chunk_size=phase_run.chunk_for(batch, seeds))
    prim = dataclasses.replace(base_cfg.primitive, num_coupling_kernels=recipe["kernels"])
    return dataclasses.replace(base_cfg, seeds=seeds, primitive=prim, phase_b=phase)


def main(argv=None):
    args = parse(argv)
    import mjx_ballcup as mb

    mb.setup_host_devices()
    from mjx_ballcup import (
        build,
        coupling,
        evaluation,
        phase_run,
        physics,
        policyfile,
        provenance,
        runfolder,
        stats,
        tuning,
    )
    from mjx_ballcup import config as config_lib

    out = args.out
    os.makedirs(out, exist_ok=True)
    provenance.record_invocation(out, args.stages, args=vars(args))  # every stage's run, in order
    say = lambda m: print(m, flush=True)  # noqa: E731
    # the ablation's programs: the fields' own defaults around each recipe; the final programs: the main job's
    # configuration, seed by seed; both on the physics the shipped results were computed with
    dev_cfg = config_lib.override(config_lib.Config(), {"task.backend": physics.SHIPPED})
    base_cfg = config_lib.override(config_lib.default_config(), {"task.backend": physics.SHIPPED})
    env = build.load_env(base_cfg)
    coupled0, params_a, _ = policyfile.load_policy(args.base_policy)
    prim = params_a.primitive
    w_a = params_a.weights.w
    default_gains = build.hand_gains(dev_cfg)  # the first-guess gains kp 20, kd 4

    def coupled_for(kernels):
        return dataclasses.replace(coupled0, num_coupling_kernels=kernels)

    # ---------------------------------------------------------------------------------------- tuned PD search
    pd_path = os.path.join(out, "pd_search.json")
    if "pd" in args.stages and not os.path.exists(pd_path):
        say(f"PD gain search: CEM, {args.pd_iterations} iterations x {args.pd_candidates} candidates x "
            f"{args.pd_starts} training starts (seed {args.pd_seed}) at {args.pd_noise:g}x")
        t0 = time.perf_counter()
        res = tuning.search(env, coupled0, params_a, noise_scale=args.pd_noise, seed=args.pd_seed,
                            iterations=args.pd_iterations, candidates=args.pd_candidates, starts=args.pd_starts,
                            log=say, backend=base_cfg.task.backend)
        runfolder.write_json(pd_path, dict(gains=tuning.as_dict(res.gains), history=res.history,
                                            noise_scale=args.pd_noise, seed=args.pd_seed,
                                            seconds=time.perf_counter() - t0, base_policy=args.base_policy))
    pd = runfolder.read_json(pd_path)
    if pd is None:
        raise SystemExit(f"{pd_path} is missing: run the pd stage first")
    gains = tuning.from_dict(pd["gains"])
    tuned_pd = coupling.PolicyParams(tuning.pd_weights(coupled0, prim, w_a, gains), prim)
    if not os.path.exists(os.path.join(out, "policy_tuned_pd.npz")):
        policyfile.save_policy(os.path.join(out, "policy_tuned_pd.npz"), coupled0, tuned_pd,
                               dict(coupling="tuned PD", gains=pd["gains"], search="pd_search.json",
                                    base_policy=args.base_policy))

    def start_weights(recipe):
        c = coupled_for(recipe["kernels"])
        if recipe["start"] == "tuned":
            return c, tuning.pd_weights(c, prim, w_a, gains)
        if recipe["start"] == "default":
            return c, coupling.hand_tuned(c, prim, w_a, **default_gains)
        return c, coupling.zero_coupling(c, w_a)

    def learn(name, recipe, seeds, iterations, cfg0):
        """Seeds one after another, each a single-seed program whose rollouts split over the host devices (the
        compiled step is shared by the seeds; a seed-vmapped program kept ~1.15 of 2 cores busy here, this ~2).
        A curriculum runs its noise levels as consecutive programs (run folders stage0_2x, stage1_3x, ... of the
        seed), each from the last one's mean: PoWER over this iteration's samples (reuse_history off) and a
        constant std carry nothing else, so this is the one run with a noise schedule. Stage k's random numbers
        come from seed s + CURRICULUM_SEED_STRIDE * k (not the last stage's again)."""
        c, w0 = start_weights(recipe)
        stages = curriculum_stages(recipe, iterations)
        if len(stages) > 1 and (recipe["reuse_history"] or recipe["adapt_variance"] or recipe["sigma_decay"] != 1.0):
            raise SystemExit(f"{name}: a curriculum carries only the mean from stage to stage; with reuse_history, "
                             "adapt_variance or sigma_decay the strategy's state would be lost between the stages")
        results = []
        for s in range(seeds):
            w, trials, wall = w0, 0, 0.0
            for k, (noise, n_it) in enumerate(stages):
                cfg = dataclasses.replace(recipe_config(cfg0, recipe | dict(noise=noise), 1, n_it),
                                          seed=s + CURRICULUM_SEED_STRIDE * k)
                folder = (os.path.join(out, name, f"seed{s}") if len(stages) == 1 else
                          os.path.join(out, name, f"seed{s}", f"stage{k}_{noise:g}x"))
                res = phase_run.run_in_folder(folder, cfg, "b", env, c, w, prim, recipe=recipe, stage=k,
                                             log=lambda m, s=s, k=k: say(f"{name} seed {s}"
                                                                         + (f" stage {k}" if len(stages) > 1 else "")
                                                                         + f": {m}"))
                w, trials, wall = res.params.weights, trials + res.info["trials"], wall + res.info["wall_s"]
            results.append(res._replace(info=res.info | dict(trials=trials, wall_s=wall, stages=stages)))
        return c, results

    def success(c, params_list, levels, num, seed):
        """Per policy: {level: rate}; rows with Wilson intervals (0x: the nominal start, n = 1)."""
        return evaluation.success_by_level(env, c, base_cfg.rollout, params_list, levels, num, seed,
                                           backend=base_cfg.task.backend)

    table = stats.seed_table

    # --------------------------------------------------------------------------------------------- ablation
    abl_path = os.path.join(out, "ablation.json")
    if "ablation" in args.stages:
        abl = runfolder.read_json(abl_path, {}) or {}
        names = [n for n, _, _ in ABLATION] if args.ablation is None else args.ablation
        if "pd" not in abl.get("_baselines", {}):
            base_rows = success(coupled0, [tuned_pd], args.dev_levels, args.dev_num, VALIDATION_SEED)
            abl["_baselines"] = dict(pd=table(base_rows))
            runfolder.write_json(abl_path, abl)
        for name, what, overrides in ABLATION:
            if name not in names or name in abl:
                continue
            recipe = DEV | dict(iterations=args.dev_iterations) | overrides
            c, res = learn(f"ablation/{name}", recipe, args.dev_seeds, recipe["iterations"], dev_cfg)
            rows = success(c, [r.params for r in res], args.dev_levels, args.dev_num, VALIDATION_SEED)
            abl[name] = dict(what=what, recipe=recipe, trials=res[0].info.get("trials"), seeds=args.dev_seeds,
                             validation=table(rows), rows=rows)
            runfolder.write_json(abl_path, abl)
            say(f"{name} ({what}): validation " + ", ".join(
                f"{lvl:g}x {100 * t['median']:.1f} %" for lvl, t in abl[name]["validation"].items()))

    # ---------------------------------------------------------------------------------------- final + test
    FINAL = final_recipe()
    iterations = args.iterations or FINAL["iterations"]
    test_path = os.path.join(out, "test.json")
    if "final" in args.stages or "test" in args.stages:
        if not args.quick and tuning.as_dict(gains) != tuning.as_dict(tuning.from_dict(dict(
                kp=base_cfg.primitive.hand_kp, kd=base_cfg.primitive.hand_kd, t_on=base_cfg.primitive.hand_t_on))):
            raise SystemExit(f"the searched gains ({pd_path}) differ from mjx_ballcup.config.TUNED_PD: copy them there "
                             "so that the main job starts from the same PD coupling")
        c, res = learn("final", FINAL, args.seeds, iterations, base_cfg)
    if "test" in args.stages:
        test = runfolder.read_json(test_path)
        default_pd = coupling.PolicyParams(coupling.hand_tuned(coupled0, prim, w_a, **default_gains), prim)
        none = coupling.PolicyParams(coupling.zero_coupling(coupled0, w_a), prim)
        baselines = (("none", none), ("default_pd", default_pd), ("tuned_pd", tuned_pd))
        if test is not None and (test["seed"], test["num"], len(res)) != (
                args.test_seed, args.test_num, len(next(iter(test["learned_table"].values()))["per_seed"])):
            raise SystemExit(f"{test_path} was measured with --test-seed {test['seed']} --test-num {test['num']} "
                             "and another number of seeds: name another --out to test otherwise")
        # a first run measures every level; a later one only the levels test.json lacks, on the same starts and
        # policies (the shipped seed was chosen once and stays)
        levels = args.test_levels if test is None else missing_levels(test["learned"], args.test_levels)
        if levels:
            say("test: " + ("" if test is None else f"levels {', '.join(f'{lv:g}x' for lv in levels)} added, ")
                + f"{args.test_num} starts of seed {args.test_seed} per level and policy")
            t0 = time.perf_counter()
            base_rows = {k: success(coupled0, [p], levels, args.test_num, args.test_seed) for k, p in baselines}
            learned_rows = success(c, [r.params for r in res], levels, args.test_num, args.test_seed)
            if test is None:
                per = table(learned_rows)
                hard = [lvl for lvl in per if lvl >= 3] or list(per)
                score = [np.mean([per[lvl]["per_seed"][i] for lvl in hard]) for i in range(args.seeds)]
                median_seed = int(np.argsort(score)[(len(score) - 1) // 2])  # the lower median of the hard levels
                policyfile.save_policy(os.path.join(out, "policy_learned.npz"), c, res[median_seed].params,
                                       dict(coupling="learned", seed=base_cfg.seed + median_seed, recipe=FINAL,
                                            chosen="median seed by mean test success at >= 3x", program="final"))
                test = dict(seed=args.test_seed, num=args.test_num, train_noise=FINAL["noise"], recipe=FINAL,
                            baselines=base_rows, learned=learned_rows, median_seed=median_seed,
                            seconds=time.perf_counter() - t0)
            else:
                test["baselines"] = {k: by_level(test["baselines"][k] + base_rows[k]) for k in base_rows}
                test["learned"] = by_level(test["learned"] + learned_rows)
                test.setdefault("added", []).append(dict(levels=levels, seconds=time.perf_counter() - t0,
                                                         date=provenance.meta()["date"]))
            test["learned_table"] = table(test["learned"])
            runfolder.write_json(test_path, test)

    # ------------------------------------------------------------------- the paper protocol on test starts
    paper_path = os.path.join(out, "paper_test.json")
    if "paper" in args.stages:
        done = runfolder.read_json(paper_path, {}) or {}
        study_b = os.path.join(args.paper_protocol, "b")  # experiments/paper_protocol.py's phase (b) study
        pp = (runfolder.read_json(os.path.join(study_b, "store.json"), {}) or {}).get("fixed")
        if pp is None:
            raise SystemExit(f"{study_b}/store.json is missing: run `python experiments/paper_protocol.py "
                             f"--out {args.paper_protocol}` first, or name its folder with --paper-protocol")
        index = {v["label"]: v["index"] for v in pp["values"]}
        for name in args.paper_variants:
            if name not in index:
                raise SystemExit(f"--paper-variants {name}: the study {study_b} has {sorted(index)}")
            entry = done.get(name, dict(rows=[]))
            if entry["rows"] and (entry["num"], entry["seed"]) != (args.paper_num, args.test_seed):
                raise SystemExit(f"{paper_path}: {name} was measured with --paper-num {entry['num']} --test-seed "
                                 f"{entry['seed']}: name another --out to test otherwise")
            changes = next(v["changes"] for v in pp["values"] if v["label"] == name)
            what = "the paper preset's phase (b) from reproduce_a_hand" + (
                " with " + ", ".join(f"{k} = {v}" for k, v in changes.items()) if changes else "")
            if entry["rows"] and entry.get("what") != what:  # a description, not a measurement: kept current
                done[name] = entry | dict(what=what)
                runfolder.write_json(paper_path, done)
            levels = missing_levels(entry["rows"], args.test_levels)
            if not levels:
                continue
            folder = os.path.join(study_b, "runs", f"b0_{index[name]}")  # one run folder per value (its points)
            cfg_b = runfolder.read_json(os.path.join(folder, "config.json"))
            if cfg_b is None or not phase_run.is_finished_folder(folder, config_lib.load(
                    os.path.join(folder, "config.json"))):  # the study is evidence in git; its run folders are not
                raise SystemExit(f"{folder} holds no finished run (run folders are not kept in git): run `python "
                                 f"experiments/paper_protocol.py --out {args.paper_protocol} --studies b` to make "
                                 "its policies, or leave the paper stage out (--stages)")
            seeds = cfg_b["seeds"]
            loaded = [policyfile.load_policy(phase_run.policy_path(os.path.join(folder, "phase_b"), i, cfg_b["seed"]))
                      for i in range(seeds)]
            if any(lc != coupled0 for lc, _, _ in loaded):
                raise SystemExit(f"{folder}: its policies' coupling shape differs from the shipped phase (a) policy's")
            say(f"paper protocol {name}: {seeds} seeds, {args.paper_num} test starts per level and seed, levels "
                + ", ".join(f"{lv:g}x" for lv in levels))
            t0 = time.perf_counter()
            rows = by_level(entry["rows"] + success(coupled0, [p for _, p, _ in loaded], levels, args.paper_num,
                                                    args.test_seed))
            trials = cfg_b["phase_b"]["iterations"] * cfg_b["phase_b"]["samples"] * cfg_b["phase_b"]["conditions"]
            done[name] = dict(what=what, seeds=seeds, trials=trials,
                              num=args.paper_num, seed=args.test_seed, physics_learned=cfg_b["task"]["backend"],
                              rows=rows, table=table(rows),
                              seconds=entry.get("seconds", 0.0) + time.perf_counter() - t0)
            runfolder.write_json(paper_path, done)
            say(f"paper protocol {name}: test medians " + ", ".join(
                f"{lv:g}x {100 * t['median']:.1f} %" for lv, t in table(rows).items()))

    # ------------------------------------------------------------------------------------ C MuJoCo replay
    creplay_path = os.path.join(out, "creplay.json")
    if "creplay" in args.stages and not os.path.exists(creplay_path):
        rows = creplay(env, args, {"tuned_pd": os.path.join(out, "policy_tuned_pd.npz"),
                                   "learned": os.path.join(out, "policy_learned.npz")}, base_cfg, say)
        runfolder.write_json(creplay_path, rows)

    # ----------------------------------------------------------------------------- long learning curves
    long_path = os.path.join(out, "long.json")
    if "long" in args.stages:
        done = runfolder.read_json(long_path, {}) or {}
        c, w0 = start_weights(FINAL)
        points = sorted(set(args.long_points))
        for s in range(args.long_seeds):
            folder = os.path.join(out, "long", f"seed{s}")
            for n_it in points:
                tag = f"seed{s}@{n_it}"
                if tag in done:
                    continue
                cfg = dataclasses.replace(recipe_config(base_cfg, FINAL, 1, n_it), seed=s)
                res = phase_run.extend_in_folder(folder, cfg, env, c, w0, prim, checkpoint_every=points[-1],
                                                log=lambda m, s=s: say(f"long seed {s}: {m}"), recipe=FINAL,
                                                points=points)
                policyfile.save_policy(os.path.join(folder, f"policy_it{n_it}.npz"), c, res.params,
                                       dict(coupling="learned", recipe=FINAL, iterations=n_it, seed=s))
                rows = success(c, [res.params], args.dev_levels, args.dev_num, VALIDATION_SEED)
                done[tag] = dict(seed=s, iterations=n_it, trials=res.info.get("trials"),
                                 validation={f"{r['noise_scale']:g}": r["success_rate"] for r in rows})
                runfolder.write_json(long_path, done)
                say(f"long seed {s}, {n_it} iterations ({done[tag]['trials']} trials): validation " + ", ".join(
                    f"{k}x {100 * v:.1f} %" for k, v in done[tag]["validation"].items()))

    if "report" in args.stages:
        report(out, args)
    return 0


def missing_levels(rows: list[dict], levels) -> list[float]:
    """The levels of ``levels`` that no row of ``rows`` (success_by_level's) was measured at."""
    have = {float(r["noise_scale"]) for r in rows}
    return [float(lv) for lv in levels if float(lv) not in have]


def by_level(rows: list[dict]) -> list[dict]:
    """Rows sorted by noise level, then policy (a stable order for merged measurements)."""
    return sorted(rows, key=lambda r: (float(r["noise_scale"]), r.get("policy", 0)))


def converged_model(env):
    """A copy of the C model with a converged solver: many Newton iterations, tight tolerance (float64 in C)."""
    import copy

    m = copy.deepcopy(env.mj_model)
    m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance, m.opt.ls_tolerance = 100, 50, 1e-12, 1e-6
    return m


def _c_success(job):
    """One C MuJoCo rollout (in a worker process): job = (policy file, qpos, qvel, horizon, substeps) -> success."""
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import osc, policyfile
    from mjx_ballcup import reference as ref_lib

    path, qpos, qvel, horizon, sub = job
    cache = _c_success.__dict__.setdefault("cache", {})
    if path not in cache:
        env = env_lib.load()
        coupled, params, _ = policyfile.load_policy(path)
        cache[path] = (env, converged_model(env), ref_lib.CoupledPrimitiveNP(coupled, params))
    env, model, ref = cache[path]
    rec = ref_lib.coupled_rollout(env, ref, qpos, qvel, horizon, sub, osc.OSCGains(), model=model, full=True)
    sig = env_lib.task_signals(env, *(np.asarray(rec[k], np.float32) for k in ("cup_pos", "cup_rot", "ball_pos",
                                                                             "ball_vel")),
                               target_pos=np.asarray(rec["target_pos"], np.float32),
                               torque=np.asarray(rec["torque"], np.float32))
    return bool(sig.success)


def creplay(env, args, policies: dict, base_cfg, say):
    """policies: name -> policy file. C MuJoCo (converged, one process per core) vs MJX on the same test starts."""
    import multiprocessing

    import jax

    from mjx_ballcup import env as env_lib
    from mjx_ballcup import evaluation, policyfile, stats

    out = {}
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that runs XLA
    with ctx.Pool(os.cpu_count() or 1) as pool:
        for name, path in policies.items():
            c, params, _ = policyfile.load_policy(path)
            sub = round(c.control_dt / env.timestep)
            n = args.creplay_num
            ndev = len(jax.devices())
            ev = evaluation.make_evaluator(env, c, base_cfg.rollout, sharding=None, backend=base_cfg.task.backend)
            for level in args.creplay_levels:
                keys = jax.random.split(jax.random.key(args.test_seed), n + (-n) % ndev)[:n]  # the test starts
                task = env_lib.noise(level)
                m_succ = np.asarray(jax.device_get(ev(params, keys, task)).success)
                data = jax.device_get(jax.vmap(lambda k: env_lib.reset(k, env, task))(keys))
                t0 = time.perf_counter()
                jobs = [(path, np.asarray(data.qpos[i], np.float64), np.asarray(data.qvel[i], np.float64),
                         base_cfg.rollout.horizon, sub) for i in range(n)]
                c_succ = np.asarray(pool.map(_c_success, jobs, chunksize=max(1, n // (4 * (os.cpu_count() or 1)))))
                k_c, k_m = int(c_succ.sum()), int(m_succ.sum())
                key = f"{name}@{level:g}"
                out[key] = dict(policy=name, noise_scale=level, n=n, c_mujoco=k_c / n,
                                c_ci95=stats.wilson_interval(k_c, n), mjx=k_m / n,
                                mjx_ci95=stats.wilson_interval(k_m, n), agree=float(np.mean(c_succ == m_succ)),
                                c_seconds=time.perf_counter() - t0)
                say(f"C MuJoCo replay {name} {level:g}x: C {100 * k_c / n:.1f} %, MJX {100 * k_m / n:.1f} % on the same "
                    f"{n} starts, same outcome on {100 * out[key]['agree']:.1f} % ({out[key]['c_seconds']:.0f} s)")
    return out


def report(out, args):
    """report.md and robustness.png from ablation.json and test.json (tables only from those files)."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_ballcup import runfolder

    read = lambda n: json.load(open(os.path.join(out, n))) if os.path.exists(os.path.join(out, n)) else None  # noqa
    pd, abl, test, crep = read("pd_search.json"), read("ablation.json"), read("test.json"), read("creplay.json")
    paper = read("paper_test.json") or {}
    lines = ["# Robustness: learned coupling vs a tuned PD coupling", "",
             f"Command: `python experiments/robust.py --out {out}` (machine and versions in meta.json).", ""]
    if pd:
        g = pd["gains"]
        lines += [f"Tuned PD (CEM on training starts of seed {pd['seed']} at {pd['noise_scale']:g}x, by success + "
                  f"return): kp = {', '.join(f'{v:.0f}' for v in g['kp'])} m/s^2/m (x, y, z), kd = "
                  f"{', '.join(f'{v:.1f}' for v in g['kd'])} m/s^2/(m/s), onset {g['t_on']:.2f} s "
                  f"({pd['seconds']:.0f} s).", ""]
    round1 = read(os.path.join(ROUND1, "test.json"))
    if test:
        levels = sorted({r["noise_scale"] for r in test["learned"]})
        lines += [f"## Test starts (seed {test['seed']}, {test['num']} per level; 0x is the nominal start, n = 1)", "",
                  "| coupling | " + " | ".join(f"{lv:g}x" for lv in levels) + " |",
                  "|---|" + "---|" * len(levels)]
        labels = dict(none="none (phase (a)'s w, no coupling)", default_pd="PD, first-guess gains (kp 20, kd 4)",
                      tuned_pd="**tuned PD** (the baseline)")
        for name, rows in test["baselines"].items():
            cells = []
            for lv in levels:
                r = next(r for r in rows if r["noise_scale"] == lv)
                cells.append(f"{100 * r['success_rate']:.1f} [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}]"
                             if r["n"] > 1 else f"{100 * r['success_rate']:.0f}")
            lines.append(f"| {labels.get(name, name)} | " + " | ".join(cells) + " |")
        t = {float(k): v for k, v in test["learned_table"].items()}
        lines.append(f"| **learned**: median of {len(t[levels[0]]['per_seed'])} seeds [min, max] | " + " | ".join(
            f"{100 * t[lv]['median']:.1f} [{100 * t[lv]['min']:.1f}, {100 * t[lv]['max']:.1f}]" for lv in levels) + " |")
        paper_t = {name: {float(k): v for k, v in e["table"].items()} for name, e in paper.items()}
        for name, e in paper.items():
            lines.append(f"| learned, paper protocol ({name}: {e['trials']} trials): median of {e['seeds']} seeds "
                         f"[min, max], {e['num']} starts each | " + " | ".join(
                             f"{100 * paper_t[name][lv]['median']:.1f} [{100 * paper_t[name][lv]['min']:.1f}, "
                             f"{100 * paper_t[name][lv]['max']:.1f}]" if lv in paper_t[name] else "-"
                             for lv in levels) + " |")
        rec0 = test.get("recipe", {})  # ablation variants that ran the final recipe: their seeds are final seeds too
        shared = {n: e["seeds"] for n, e in (abl or {}).items()
                  if not n.startswith("_") and e.get("recipe") == rec0}
        n_shared = max(shared.values(), default=0)
        if n_shared:
            ind = {lv: [x for i, x in enumerate(t[lv]["per_seed"]) if i >= n_shared] for lv in levels}
            lines.append(f"| learned, the {len(ind[levels[0]])} seeds no selection run shares: median [min, max] | "
                         + " | ".join(f"{100 * np.median(ind[lv]):.1f} [{100 * min(ind[lv]):.1f}, "
                                      f"{100 * max(ind[lv]):.1f}]" for lv in levels) + " |")
        lines += ["", f"Shipped learned policy: seed index {test['median_seed']} (median by mean success at >= 3x).", ""]
        if n_shared:
            lines += [f"Seeds by role: the final recipe learned with seeds 0-{len(t[levels[0]]['per_seed']) - 1}; "
                      f"seeds 0-{n_shared - 1} are the same programs as the ablation's "
                      f"{', '.join(sorted(shared))} seeds 0-{n_shared - 1} (the same recipe and seeds), whose "
                      "validation score chose the recipe: they are not independent of that choice"
                      + (", and the shipped policy is one of them" if test["median_seed"] < n_shared else "")
                      + ". The row of the seeds no selection run shares leaves them out. The shipped seed was picked "
                      "by its success on these test starts, so its own rates here are not held out.", ""]
        for name, e in paper.items():
            lines += [f"Paper protocol `{name}` (experiments/paper_protocol.py, learned on the "
                      f"{PHYSICS_NAMES.get(e['physics_learned'], e['physics_learned'])} physics, tested here on the "
                      f"same starts and physics as the rows above): {e['what']}.", ""]
        rec = test.get("recipe", {})
        lines += ["Learning recipe (chosen on validation starts): " + ", ".join(f"{k} {v}" for k, v in rec.items())
                  + ".", ""]
        fig, ax = plt.subplots(figsize=(9, 4))
        for name, rows in test["baselines"].items():
            ax.plot(levels, [100 * next(r for r in rows if r["noise_scale"] == lv)["success_rate"] for lv in levels],
                    "o-", label=labels.get(name, name).replace("**", ""))
        med, lo, hi = ([100 * t[lv][k] for lv in levels] for k in ("median", "min", "max"))
        ax.plot(levels, med, "o-", color="k", label="learned (median of seeds)")
        ax.fill_between(levels, lo, hi, color="k", alpha=0.15, label="learned (range of seeds)")
        for name in paper_t:
            lv_p = [lv for lv in levels if lv in paper_t[name]]
            ax.plot(lv_p, [100 * paper_t[name][lv]["median"] for lv in lv_p], "s--",
                    label=f"learned, paper protocol {name} (median of seeds)")
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.set_xlabel("start noise (x the paper's training stds)")
        ax.set_ylabel("success on test starts (%)")
        fig.tight_layout()
        fig.savefig(os.path.join(out, "robustness.png"), dpi=120)
        plt.close(fig)
    if round1:
        lv1 = sorted({r["noise_scale"] for r in round1["learned"]})
        t1 = {float(k): v for k, v in round1["learned_table"].items()}
        pd1 = round1["baselines"]["tuned_pd"]
        rec1 = round1.get("recipe", {})
        changed = {k: (v, test["recipe"].get(k)) for k, v in rec1.items() if test and test["recipe"].get(k) != v}
        lines += [f"## First final recipe, on its test starts (seed {round1['seed']}, {round1['num']} per level)", "",
                  f"From {ROUND1}/ (the first final recipe; these test starts have been seen since, so the recipe above "
                  "was chosen on validation starts and tested on a fresh seed). It differs from the recipe above in: "
                  + (", ".join(f"{k} {a} (now {b})" for k, (a, b) in changed.items()) or "nothing") + ".", "",
                  "| coupling | " + " | ".join(f"{lv:g}x" for lv in lv1) + " |", "|---|" + "---|" * len(lv1),
                  "| tuned PD | " + " | ".join(
                      f"{100 * next(r for r in pd1 if r['noise_scale'] == lv)['success_rate']:.1f}" for lv in lv1) + " |",
                  f"| learned, first recipe: median of {len(t1[lv1[0]]['per_seed'])} seeds [min, max] | " + " | ".join(
                      f"{100 * t1[lv]['median']:.1f} [{100 * t1[lv]['min']:.1f}, {100 * t1[lv]['max']:.1f}]"
                      for lv in lv1) + " |", ""]
    runfolder.archive_metrics(out, "final/seed*/phase_b/metrics.csv")  # the curves the figure draws, kept in git
    curves = runfolder.metrics_paths(out, os.path.join("final", "seed*", "phase_b", "metrics.csv"))
    if curves:
        runs = []
        for path in curves:
            rows = runfolder.read_metrics(out, path)
            runs.append((np.array([float(r["trials"]) for r in rows]),
                         np.array([float(r["mean_policy_success"]) for r in rows]),
                         np.array([float(r["success_rate"]) for r in rows])))
        n = min(len(r[0]) for r in runs)
        trials = runs[0][0][:n]
        fig, ax = plt.subplots(figsize=(6, 4))
        starts = (test or {}).get("recipe", final_recipe())["conditions"]  # the mean policy runs on the iteration's
        for i, (label, color) in enumerate(((f"mean policy (the iteration's {starts} starts)", "k"),
                                            ("exploration samples", "C0"))):
            y = 100 * np.stack([r[1 + i][:n] for r in runs])
            ax.plot(trials, np.median(y, 0), color=color, label=f"learned, {label}: median of {len(runs)} seeds")
            ax.fill_between(trials, y.min(0), y.max(0), color=color, alpha=0.15)
        if test:
            noise = test.get("train_noise", final_recipe()["noise"])
            row = next((r for r in test["baselines"]["tuned_pd"] if r["noise_scale"] == noise), None)
            if row:
                ax.axhline(100 * row["success_rate"], color="C3", ls="--",
                           label=f"tuned PD at {noise:g}x (test starts)")
        ax.set_xlabel("trials per seed")
        ax.set_ylabel("success on training starts (%)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "learning_curves.png"), dpi=120)
        plt.close(fig)
    if abl:
        pdv = abl.get("_baselines", {}).get("pd", {})
        levels = sorted(pdv, key=float)
        n_val = next((a["rows"][0]["n"] for k, a in abl.items() if k != "_baselines" and a.get("rows")), "?")
        lines += ["## Ablation on validation starts (seed 1000003), one change at a time",
                  "", f"{n_val} validation starts per level and seed; each cell the median of the seeds (min, max). "
                  "The development recipe: " + ", ".join(f"{k} {v}" for k, v in DEV.items()) + ".",
                  "", "| variant | trials/seed | seeds | " + " | ".join(f"{float(lv):g}x" for lv in levels) + " |",
                  "|---|---|---|" + "---|" * len(levels),
                  "| tuned PD (no learning) | 0 | - | " + " | ".join(f"{100 * pdv[lv]['median']:.1f}" for lv in levels)
                  + " |"]
        for name, what, _ in ABLATION:
            if name in abl:
                a = abl[name]
                lines.append(f"| {what} | {a['trials']} | {a['seeds']} | " + " | ".join(
                    f"{100 * a['validation'][lv]['median']:.1f} ({100 * a['validation'][lv]['min']:.1f}, "
                    f"{100 * a['validation'][lv]['max']:.1f})" if lv in a["validation"] else "-" for lv in levels)
                    + " |")
        missing = [name for name, _, _ in ABLATION if name not in abl]
        if missing:
            lines += ["", f"Not run: {', '.join(missing)}."]
        lines.append("")
    long = read("long.json")
    if long:
        pts = sorted({v["iterations"] for v in long.values()})
        lv = sorted({k for v in long.values() for k in v["validation"]}, key=float)
        pdv = (abl or {}).get("_baselines", {}).get("pd", {})
        lines += ["## Long runs: the final recipe continued (validation starts, seed 1000003)", "",
                  f"{args.dev_num} validation starts per level; each cell the median of the seeds (min, max); one run "
                  "per seed, extended on resume, evaluated at each point.", "",
                  "| iterations | trials/seed | seeds | " + " | ".join(f"{float(x):g}x" for x in lv) + " |",
                  "|---|---|---|" + "---|" * len(lv)]
        if pdv:
            lines.append("| tuned PD | 0 | - | " + " | ".join(
                f"{100 * pdv[f'{float(x):.1f}']['median']:.1f}" if f"{float(x):.1f}" in pdv else "-" for x in lv) + " |")
        curves = {}
        for n_it in pts:
            got = [v for v in long.values() if v["iterations"] == n_it]
            cells = []
            for x in lv:
                vals = [100 * g["validation"][x] for g in got]
                curves.setdefault(x, []).append((got[0]["trials"], np.median(vals), min(vals), max(vals)))
                cells.append(f"{np.median(vals):.1f} ({min(vals):.1f}, {max(vals):.1f})")
            lines.append(f"| {n_it} | {got[0]['trials']} | {len(got)} | " + " | ".join(cells) + " |")
        lines.append("")
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, (x, c) in enumerate(curves.items()):
            t_, med, lo, hi = map(np.asarray, zip(*c))
            ax.plot(t_, med, "o-", color=f"C{i}", label=f"learned at {float(x):g}x (median of seeds)")
            ax.fill_between(t_, lo, hi, color=f"C{i}", alpha=0.15)
            if f"{float(x):.1f}" in pdv:
                ax.axhline(100 * pdv[f"{float(x):.1f}"]["median"], color=f"C{i}", ls="--", lw=1,
                           label=f"tuned PD at {float(x):g}x")
        ax.set_xscale("log")
        ax.set_xlabel("trials per seed")
        ax.set_ylabel("success on validation starts (%)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "long_curves.png"), dpi=120)
        plt.close(fig)
    if crep:
        lines += ["## C MuJoCo replay, converged solver (100 Newton iterations, tolerance 1e-12, float64)", "",
                  "| policy | noise | n | C MuJoCo | MJX | same outcome |", "|---|---|---|---|---|---|"]
        for r in crep.values():
            lines.append(f"| {r['policy']} | {r['noise_scale']:g}x | {r['n']} | {100 * r['c_mujoco']:.1f} | "
                         f"{100 * r['mjx']:.1f} | {100 * r['agree']:.1f} % |")
        lines.append("")
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
