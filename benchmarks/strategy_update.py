"""What each policy-search method's own update costs, without the rollouts, side by side in one run.

The strategies of the comparison's batched protocol (``mjx_ballcup.method_params``: the same settings, sigma at 1x)
on the phase-(b) problem's parameter vector (the coupled primitive from the shipped phase-(a) policy, 471 numbers,
the 198 coupling gains searched), S samples x P starts x T steps of made-up log-rewards: one jitted ``ask`` +
``tell``, vmapped over --seeds seeds as the comparison runs them. Rows: the best of --repeats warm calls of --calls
updates each (ms per update of all seeds), the methods taking turns; the last column puts it beside one rollout
iteration of the same sizes when --iteration-s is given (the comparison's measured learning seconds per iteration).

Writes ``<out>/strategy_update.json`` and ``.md``. Example:
  python benchmarks/strategy_update.py --out benchmarks/results/strategy_update
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse(argv=None):
    from mjx_ballcup.cli_flags import positive_int

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--samples", type=positive_int, default=24)
    p.add_argument("--conditions", type=positive_int, default=4)
    p.add_argument("--horizon", type=positive_int, default=200)
    p.add_argument("--seeds", type=positive_int, default=10)
    p.add_argument("--calls", type=positive_int, default=20, help="updates per timed call")
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--iteration-s", type=float, default=None,
                   help="seconds of one learning iteration of these sizes (all seeds), for the ratio column")
    return p.parse_args(argv)


def main(argv=None):
    args = parse(argv)
    import jax
    import numpy as np

    from mjx_ballcup import build, coupling, method_params, policyfile, provenance, strategies
    from mjx_ballcup import config as config_lib
    from mjx_ballcup.types import Evaluation

    cfg = config_lib.default_config()
    coupled, params_a, _ = policyfile.load_policy(method_params.START)
    w0 = coupling.hand_tuned(coupled, params_a.primitive, params_a.weights.w, **build.hand_gains(cfg))
    theta0, _, group = coupling.flatten(w0)
    dims = int(theta0.shape[0])
    S, P, T = args.samples, args.conditions, args.horizon
    sigma = tuple(float(s) for s in cfg.phase_b.strategy.sigma)

    rows = {}
    fns = {}
    for method in method_params.METHODS:  # the batched protocol's fixed settings, sigma at 1x (RWR's x0.25 too:
        fixed = method_params.candidate("batched", method).changes  # an update's cost does not depend on it)
        fixed = {f: v for f, v in fixed.items() if f != "phase_b.strategy.sigma"}
        st_cfg = config_lib.override(cfg, fixed).phase_b.strategy
        assert tuple(st_cfg.sigma) == sigma
        strat = strategies.make(st_cfg, dims, S, group=group,
                                log_basis=coupling.parameter_log_basis(coupled, params_a.primitive, T))
        hp = strat.default_params()

        def updates(state, key, strat=strat, hp=hp):
            def one(carry, k):
                st = carry
                ka, kr = jax.random.split(k)
                samples, st = strat.ask(ka, st, hp)
                log_rewards = jax.random.normal(kr, (S, P, T)) - 8.0
                log_ret = jax.nn.logsumexp(log_rewards, axis=2).mean(axis=1)
                st, _ = strat.tell(st, samples, Evaluation(log_ret=log_ret, log_rewards=log_rewards), hp)
                return st, samples[0, 0]
            return jax.lax.scan(one, state, jax.random.split(key, args.calls))

        init = jax.vmap(lambda k, strat=strat, hp=hp: strat.init(k, theta0, hp))
        run = jax.jit(jax.vmap(updates))
        keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
        state = init(keys)
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, keys))
        rows[method] = dict(compile_s=time.perf_counter() - t0, times=[])
        fns[method] = (run, state, keys)
    for _ in range(args.repeats):  # the methods take turns: a drift of the machine's speed hits them all
        for method, (run, state, keys) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(run(state, keys))
            rows[method]["times"].append((time.perf_counter() - t0) / args.calls)
    meta = provenance.meta()
    lines = [f"# One strategy update (ask + tell), {args.seeds} seeds vmapped, {dims} parameters "
             f"({int(np.sum(np.asarray(sigma)[np.asarray(group)] > 0))} searched), S = {S}, P = {P}, T = {T}", "",
             f"{meta['processor']}, {meta['cpu_count']} cores, jax {meta['jax']}; best of {args.repeats} calls of "
             f"{args.calls} updates; command: `python {' '.join(sys.argv)}`", "",
             "| method | ms per update (all seeds) | compile s |" + (" share of one learning iteration |"
                                                                     if args.iteration_s else ""),
             "|---|---|---|" + ("---|" if args.iteration_s else "")]
    for method, r in rows.items():
        r["ms"] = 1e3 * min(r["times"])
        lines.append(f"| {method} | {r['ms']:.2f} | {r['compile_s']:.1f} |" + (
            f" {r['ms'] / 1e3 / args.iteration_s:.2%} |" if args.iteration_s else ""))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "strategy_update.json"), "w") as f:
        json.dump(dict(args=vars(args), rows=rows, meta=meta), f, indent=1)
    with open(os.path.join(args.out, "strategy_update.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
