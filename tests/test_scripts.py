"""The experiment and benchmark scripts answer --help, and the cheap ones run end to end at tiny sizes."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = [
    "experiments/make_demonstration.py",
    "experiments/reproduce.py",
    "experiments/render_video.py",
    "experiments/robust.py",
    "experiments/compare_strategies.py",
    "experiments/paper_protocol.py",
    "benchmarks/rollouts_per_second.py",
    "benchmarks/power_iteration.py",
    "benchmarks/c_backend.py",
    "benchmarks/c_breakdown.py",
    "benchmarks/callback_shard_map_hang.py",
    "benchmarks/jax_39103.py",
    "benchmarks/optimisations.py",
    "benchmarks/strategy_update.py",
    "benchmarks/run_all.py",
]


@pytest.mark.parametrize("script", SCRIPTS)
def test_help(script):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and "usage" in out.stdout.lower()


def test_gpu_script_parses_and_refuses_the_cpu():
    """benchmarks/gpu.sh: valid shell, its flags accepted by the benchmarks it runs, a clear error without a GPU."""
    path = os.path.join(ROOT, "benchmarks/gpu.sh")
    assert subprocess.run(["bash", "-n", path], capture_output=True).returncode == 0
    with open(path) as f:
        commands = f.read().replace("\\\n", " ").splitlines()
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import power_iteration
    import rollouts_per_second

    runs = [c.split()[1:] for c in commands if c.startswith("python benchmarks/")]
    assert [r[0] for r in runs] == ["benchmarks/rollouts_per_second.py", "benchmarks/power_iteration.py"]
    for module, run in zip((rollouts_per_second, power_iteration), runs, strict=True):
        module.parse([a.replace('"$out"', "x") for a in run[1:]])  # argparse exits on a flag it does not know
    res = subprocess.run(["bash", path], capture_output=True, text=True, timeout=120,
                         env=os.environ | {"JAX_PLATFORMS": "cpu"})
    assert res.returncode == 2 and "no accelerator" in res.stderr


@pytest.mark.parametrize(
    "script, args",
    [
        ("experiments/reproduce.py", ["--studies", "c"]),
        ("experiments/render_video.py", ["--policy", "p.npz", "--out", "x", "--every", "0"]),
        ("benchmarks/rollouts_per_second.py", ["--out", "x", "--batch-sizes", "0"]),
        ("benchmarks/power_iteration.py", ["--out", "x", "--samples", "0"]),
        ("benchmarks/power_iteration.py", ["--out", "x", "--backends", "warp"]),
        ("benchmarks/c_backend.py", ["--out", "x", "--batch-sizes", "0"]),
        ("benchmarks/c_backend.py", ["--out", "x", "--rounds", "0"]),
        ("benchmarks/c_breakdown.py", ["--out", "x", "--horizon", "1"]),
        ("benchmarks/c_breakdown.py", ["--out", "x", "--rounds", "0"]),
        ("benchmarks/optimisations.py", ["--out", "x", "--batch", "0"]),
        ("benchmarks/optimisations.py", ["--out", "x", "--task-starts", "-1"]),
        ("benchmarks/optimisations.py", ["--out", "x", "--policy", "no_such_policy.npz"]),
        ("experiments/make_demonstration.py", ["--iterations", "0"]),
        ("experiments/robust.py", ["--stages", "nope"]),
        ("experiments/robust.py", ["--seeds", "0"]),
        ("experiments/compare_strategies.py", ["--methods", "sgd"]),
        ("experiments/compare_strategies.py", ["--test-levels", "-1"]),
        ("experiments/paper_protocol.py", ["--studies", "c"]),
        ("experiments/paper_protocol.py", ["--backend", "warp"]),
    ],
)
def test_bad_arguments(script, args):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, script)] + args, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "error" in out.stderr


def test_c_backend_tiny_writes_its_rows(tmp_path):
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/c_backend.py"), "--out", str(tmp_path),
                          "--batch-sizes", "4", "--horizon", "3", "--repeats", "1", "--rounds", "2", "--skip-mjx",
                          "--python-rollouts", "2"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "c_backend.json").read_text())
    assert [(r["kind"], r["batch"]) for r in out["rows"]] == [("open_loop", 4), ("c", 4), ("python", 2)]
    # 3 control steps (0.03 s) from a hanging ball: no start can be a catch
    assert out["meta"]["c_engine"] == "ffi" and out["rows"][1]["success_rate"] == 0.0
    assert "the c row's engine: ffi" in (tmp_path / "c_backend.md").read_text()


def test_c_breakdown_tiny_writes_its_rows(tmp_path):
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/c_breakdown.py"), "--out", str(tmp_path),
                          "--batch", "4", "--horizon", "3", "--repeats", "1", "--rounds", "2"], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "round 2/2" in res.stdout
    out = json.loads((tmp_path / "c_breakdown.json").read_text())
    rows = out["rows"]
    assert [r["kind"] for r in rows] == ["open_loop", "host_calls", "closed_loop", "closed_loop_python", "cached"]
    assert out["meta"]["engine"] == "ffi"
    assert rows[0]["vs_open_loop"] == 1.0 and all(r["env_steps_per_s"] > 0 and r["batch"] == 4 for r in rows)
    assert (tmp_path / "c_breakdown.md").exists()


def test_make_demonstration_tiny(tmp_path):
    path = tmp_path / "demo.npz"
    out = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "experiments/make_demonstration.py"),
            "--out",
            str(path),
            "--iterations",
            "2",
            "--population",
            "16",
            "--elite",
            "4",
            "--select",
            "best",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    from mjx_ballcup import demonstration as demo_lib

    demo = demo_lib.load(str(path))
    assert len(demo.time) == 240 and demo.meta["search"]["population"] == 16
    assert (tmp_path / "demo.md").exists() and (tmp_path / "demo.png").exists()
    assert json.loads(json.dumps(demo.meta))["rate_hz"] == 120.0


@pytest.mark.slow
def test_reproduce_tiny_with_fig5_video_and_a_rerun_that_measures_nothing(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/reproduce.py"), "--out", str(out), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    meta = json.loads((out / "b" / "meta.json").read_text())
    assert len(meta["devices"]) == min(8, os.cpu_count())  # the script set up one host device per core
    a = json.loads((out / "a" / "table.json").read_text())
    assert [v["label"] for v in a["values"]] == ["paper", "batched"] and [g["trials"] for g in a["phase_a"]] == [2, 4]
    b = json.loads((out / "b" / "table.json").read_text())
    assert [v["label"] for v in b["values"]] == ["paper", "batched", "batched_2x"] and b["levels"] == [0.0, 2.0]
    assert {(r["coupling"], r["level"]) for r in b["reference"]} == {(c, lv) for c in ("none", "hand")
                                                                    for lv in (0.0, 2.0)}
    # study b's phase (a) is study a's paper value: the same program, the same numbers
    assert b["phase_a"][0]["first"] == a["phase_a"][0]["first"]
    fig = json.loads((out / "b" / "fig5.json").read_text())
    assert fig["value"] == "batched" and fig["seed"] == 0 and set(fig["success"]) == {"none", "hand", "learned"}
    assert (out / "b" / "fig5.png").exists() and (out / "b" / "fig5.npz").exists()
    # the video: made where OpenGL exists (its record in fig5.json), else a clean skip that says why
    if (out / "b" / "catch.gif").exists():
        assert fig["video"]["start_index"] == fig["start_index"] and fig["video"]["physics"] == "c"
        assert not (out / "b" / "catch.json").exists()
    else:
        assert "no OpenGL" in (out / "b" / "catch_skipped.txt").read_text()
    before = (out / "b" / "table.json").read_text()
    res = subprocess.run(cmd + ["--no-video"], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("finished earlier, skipped") == 6 and "success % per seed" not in res.stdout
    assert (out / "b" / "table.json").read_text() == before
    assert json.loads((out / "b" / "fig5.json").read_text()) == fig  # the video's record kept without the video


def test_render_video_skips_cleanly_without_opengl(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["MJX_BALLCUP_GL_BACKENDS"] = "none-such"
    res = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "experiments/render_video.py"),
            "--policy",
            "nope.npz",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert res.returncode == 0 and "no OpenGL platform" in res.stdout
    assert "none-such" in (tmp_path / "catch_skipped.txt").read_text()


@pytest.mark.slow  # compiles eight strategies' updates (about 30 s)
def test_strategy_update_benchmark_times_every_method(tmp_path):
    res = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks/strategy_update.py"), "--out", str(tmp_path), "--seeds", "2",
         "--samples", "4", "--conditions", "2", "--horizon", "10", "--calls", "2", "--repeats", "2",
         "--iteration-s", "1.0"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "strategy_update.json").read_text())
    assert set(out["rows"]) == {"power", "cem", "cmaes", "snes", "pibb", "reinforce", "enac", "rwr"}
    for r in out["rows"].values():
        assert len(r["times"]) == 2 and r["ms"] > 0 and r["compile_s"] > 0
    table = (tmp_path / "strategy_update.md").read_text()
    assert "share of one learning iteration" in table and table.count("\n| ") == 9  # header + 8 methods


def test_optimisations_model_variants_change_what_they_say_and_nothing_else():
    """benchmarks/optimisations.py's MJCF variants: each loads as the task and differs from the shipped model in its
    one change (the capsule walls' inner side at the boxes' inner radius); a model without the text it changes is
    refused by name."""
    import mujoco
    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import optimisations

    from mjx_ballcup import env as env_lib

    base = env_lib.load()
    m0 = base.mj_model
    cup = [g for g in range(m0.ngeom) if m0.geom_contype[g] or m0.geom_conaffinity[g]]
    walls = [g for g in range(m0.ngeom) if m0.geom(g).name.startswith("cup_wall")]
    got = {name: optimisations.variant_env(env_lib, name) for name in optimisations.MODEL_VARIANTS}
    assert set(got) == {"constraint_off", "condim1", "arm_limits_off", "capsule_walls", "tolerance_1e-3",
                        "timestep_5ms", "condim1_limits_off_tol"}
    for name, e in got.items():
        if name == "condim1_limits_off_tol":
            continue
        m = e.mj_model
        assert m.ngeom == m0.ngeom and m.nv == m0.nv and m.ntendon == m0.ntendon and m.tendon_limited[0], name
        same = dict(flags=m.opt.disableflags == m0.opt.disableflags, tolerance=m.opt.tolerance == m0.opt.tolerance,
                    timestep=m.opt.timestep == m0.opt.timestep,
                    condim=np.array_equal(m.geom_condim[cup], m0.geom_condim[cup]),
                    limits=np.array_equal(m.jnt_limited, m0.jnt_limited),
                    walls=np.array_equal(m.geom_type[walls], m0.geom_type[walls]))
        changed = {"constraint_off": "flags", "condim1": "condim", "arm_limits_off": "limits",
                   "capsule_walls": "walls", "tolerance_1e-3": "tolerance", "timestep_5ms": "timestep"}[name]
        assert [k for k, v in same.items() if not v] == [changed], name
    m = got["constraint_off"].mj_model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    assert set(got["condim1"].mj_model.geom_condim[cup]) == {1}
    assert not got["arm_limits_off"].mj_model.jnt_limited[:7].any() and m0.jnt_limited[:7].all()
    caps = got["capsule_walls"]
    assert set(caps.mj_model.geom_type[walls].tolist()) == {int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    assert abs(caps.geometry.cup_inner_radius - base.geometry.cup_inner_radius) < 1e-5
    top = caps.mj_model.geom_pos[walls, 2] + caps.mj_model.geom_size[walls, 1] + caps.mj_model.geom_size[walls, 0]
    np.testing.assert_allclose(top, m0.geom_pos[walls, 2] + m0.geom_size[walls, 2], atol=1e-4)  # the rim's height
    assert got["timestep_5ms"].timestep == 0.005 and got["tolerance_1e-3"].mj_model.opt.tolerance == 1e-3
    both = got["condim1_limits_off_tol"].mj_model
    assert set(both.geom_condim[cup]) == {1} and not both.jnt_limited[:7].any() and both.opt.tolerance == 1e-3
    with pytest.raises(ValueError, match="timestep"):
        optimisations.variant_xml("timestep_5ms", "<mujoco/>")
    assert optimisations.variant_xml("baseline", "<mujoco/>") == "<mujoco/>"


def test_optimisations_table_ratios_against_the_nearest_baseline_and_agreement_start_by_start(tmp_path):
    """benchmarks/optimisations.py's table from saved rows (--table-only, nothing run): each row's speed against the
    baseline row nearest in run order, its task-level agreement the share of starts with the reference's outcome; an
    --append with other task-level settings is refused."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import optimisations

    def timed(name, rps):
        return dict(variant=name, batch=2, horizon=10, compile_s=1.0, env_steps_per_s=rps * 50, rollouts_per_s=rps)

    ref = dict(variant="c_converged", solver=[100, 50], tolerance=1e-10, task_success=[1, 0, 1, 0])
    rows = [ref, timed("baseline", 10.0) | dict(task_success=[1, 0, 1, 1]), timed("condim1", 30.0),
            timed("newton_2_4", 40.0) | dict(task_success=[0, 1, 0, 1]), timed("baseline", 20.0)]
    for r in rows:
        optimisations.add_agreement(r, ref)
    assert rows[1]["task_agreement"] == 0.75 and rows[3]["task_agreement"] == 0.0 and "task_agreement" not in ref
    assert rows[1]["task_success_rate"] == 0.75 and ref["task_success_rate"] == 0.5
    out = tmp_path / "opt"
    out.mkdir()
    task = dict(policy="p.npz", starts=4, noise_scale=2.0, seed=1, horizon=200, reference="c_converged")
    (out / "optimisations.json").write_text(json.dumps(dict(task=task, rows=rows)))
    assert optimisations.main(["--out", str(out), "--table-only"]) == 0
    lines = {ln.split("|")[1].strip(): ln.split("|") for ln in (out / "optimisations.md").read_text().splitlines()[2:]}
    assert lines["condim1"][7].strip() == "3.00"  # nearest baseline: the first (10 rollouts/s), one row away
    assert lines["newton_2_4"][7].strip() == "2.00"  # nearest: the last (20), one row away
    assert lines["newton_2_4"][-2].strip() == "0.0 %"
    assert "success at 2x, 4 starts" in (out / "optimisations.md").read_text()
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/optimisations.py"), "--out", str(out),
                          "--append", "--variants", "baseline", "--task-starts", "8"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "task-level settings" in res.stderr


@pytest.mark.slow  # compiles every benchmark's programs (about 3.5 min on a 2-core AMD EPYC): the long set
def test_benchmarks_run_all_quick(tmp_path):
    res = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks/run_all.py"), "--out", str(tmp_path), "--quick"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    rps = json.loads((tmp_path / "rollouts_per_second.json").read_text())
    kinds = {r["kind"] for r in rps["rows"]}
    assert {"mjx_physics", "c_rollout", "mjx_closed_loop", "numpy_closed_loop", "mjx_horizon"} <= kinds
    assert next(r for r in rps["rows"] if r["kind"] == "numpy_closed_loop")["agreement"]  # (checked in test_reference)
    meta = rps["meta"]  # every row comes with the machine, versions and settings
    assert meta["devices"] and meta["jax"] and meta["mujoco"] and meta["settings"]["horizon"] == 10
    pw = json.loads((tmp_path / "power_iteration.json").read_text())["rows"]
    assert pw[0]["batch"] == 4 and pw[0]["seconds_median"] > 0
    op = json.loads((tmp_path / "optimisations.json").read_text())["rows"]
    assert [r["variant"] for r in op] == ["c_converged", "baseline"] and not any(r.get("failed") for r in op)
    assert op[1]["env_steps_per_s"] > 0 and 0 <= op[1]["max_ball_diff_to_converged_c_m"] < 0.05
    assert len(op[1]["task_success"]) == 4  # the agreement is the share of starts with the reference's outcome
    same = [a == b for a, b in zip(op[1]["task_success"], op[0]["task_success"], strict=True)]
    assert op[1]["task_agreement"] == sum(same) / 4
    for f in (
        "rollouts_per_second.md",
        "rollouts_per_second.png",
        "power_iteration.md",
        "optimisations.md",
        "summary.md",
        "meta.json",
    ):
        assert (tmp_path / f).exists(), f


@pytest.mark.slow  # compiles one phase-(b) program per method (about 1 min each here): the long set
def test_compare_strategies_tiny_end_to_end_one_program_per_method_and_a_rerun_that_skips(tmp_path):
    out = tmp_path / "cs"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/compare_strategies.py"), "--out", str(out), "--quick",
           "--methods", "power", "reinforce"]
    res = subprocess.run(cmd + ["--extend-edges", "0"], capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    # the grid's values are traced numbers: each method's grid x its tuning seed is ONE vmapped program, its test
    # (2 seeds) another, for phase (b) and phase (a): 4 programs per method
    assert res.stdout.count("compiled in") == 8, res.stdout[-3000:]
    assert res.stdout.count("1 seed(s) x 3 hyper-parameter values") == 4
    assert "compiled earlier in this process, reused" not in res.stdout
    tune = json.loads((out / "tune.json").read_text())
    assert set(tune) == {"power/0.5", "power/1", "power/2", "reinforce/0.01", "reinforce/0.03", "reinforce/0.1"}
    test = json.loads((out / "test.json").read_text())
    assert set(test) == {"tuned_pd", "power", "reinforce"}
    best = max((v for v in tune.values() if v["method"] == "power"), key=lambda v: v["score"])
    assert test["power"]["value"] == best["value"] and test["power"]["trials"] == 4
    assert len(test["power"]["table"]["3.0"]["per_seed"]) == 2  # both seeds of the one program evaluated
    assert json.loads((out / "meta.json").read_text())["physics"] == "c"  # the default physics on the CPU
    for f in ("meta.json", "comparison.md", "learning_curves.png",
              f"test/power/{best['value']:g}/phase_b/metrics.csv",
              f"test/power/{best['value']:g}/phase_b/policy_seed101.npz"):
        assert (out / f).exists(), f
    assert "| power |" in (out / "comparison.md").read_text()
    a = json.loads((out / "a.json").read_text())
    assert a["sizes"] == dict(demo="far", samples=2, iterations=2) and set(a["test"]) == {"power", "reinforce"}
    assert set(a["tune"]) == {"power/0.5", "power/1", "power/2", "reinforce/0.03", "reinforce/0.1", "reinforce/0.3"}
    best_a = max((v for v in a["tune"].values() if v["method"] == "power"), key=lambda v: v["score"])
    assert a["test"]["power"]["value"] == best_a["value"] and len(a["test"]["power"]["consistent"]) == 2
    assert "## Phase (a)" in (out / "comparison.md").read_text() and (out / "a_learning_curves.png").exists()
    # phase (a)'s reference: the imitation at the nominal start, coupling off and tuned PD (the far demo misses)
    assert set(a["tuned_pd"]) == {"none", "hand"} and not a["tuned_pd"]["none"]["success"]
    assert "Reference (a.json's tuned_pd)" in (out / "comparison.md").read_text()
    res = subprocess.run(cmd + ["--extend-edges", "0"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout  # nothing left to run
    # a choice at an edge of its grid: one more value beyond it, and the test again where the choice moved
    res = subprocess.run(cmd + ["--extend-edges", "1"], capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    tune2, test2 = json.loads((out / "tune.json").read_text()), json.loads((out / "test.json").read_text())
    mod = _script_module("experiments/compare_strategies.py")
    for m in ("power", "reinforce"):
        grid = mod.METHODS[m][2]
        before = {v["value"]: v["score"] for v in tune.values() if v["method"] == m}
        after = {v["value"]: v["score"] for v in tune2.values() if v["method"] == m}
        want = mod.beyond_edge(before, grid)
        assert set(after) == set(before) | ({want} if want is not None else set())
        assert want is None or tune2[f"{m}/{want:g}"]["extension"]
        best = max((v for v in tune2.values() if v["method"] == m), key=lambda v: v["score"])
        assert test2[m]["value"] == best["value"]
        moved = best["value"] != test[m]["value"]
        assert (f"{m}: the choice moved" in res.stdout) == moved
        assert (out / f"test/{m}/{best['value']:g}/phase_b/metrics.csv").exists()


def _script_module(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], os.path.join(ROOT, path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_compare_strategies_extends_a_grid_beyond_the_edge_it_chose():
    f = _script_module("experiments/compare_strategies.py").beyond_edge
    grid = (0.5, 1.0, 2.0)
    assert f({0.5: 0.8, 1.0: 0.9, 2.0: 0.7}, grid) is None  # inside: done
    assert f({0.5: 0.8, 1.0: 0.85, 2.0: 0.9}, grid) == 4.0  # the top: one ratio above
    assert f({0.5: 0.9, 1.0: 0.85, 2.0: 0.8}, grid) == 0.25  # the bottom: one ratio below
    assert f({0.5: 0.8, 1.0: 0.9, 2.0: 0.7, 0.25: 0.95}, grid) == 0.125  # still at the (new) edge
    assert f({0.5: 0.9, 1.0: 0.9, 2.0: 0.9}, grid) == 0.25  # a tie: the first tried wins, as in the choice
    assert f({20.0: 0.8, 80.0: 0.85, 320.0: 0.9}, (20.0, 80.0, 320.0)) == 1280.0  # the grid's own ratio
    assert f({1.0: 0.5}, grid) is None  # one value: nothing to extend from


def test_compare_strategies_measures_only_what_test_json_lacks_and_keeps_earlier_starts():
    mod = _script_module("experiments/compare_strategies.py")
    args = mod.parse(["--test-seed", "7", "--test-num", "10", "--test-levels", "1", "2", "3"])

    def rows(levels, rate):
        return [dict(noise_scale=float(v), policy=i, success_rate=rate) for v in levels for i in range(2)]

    assert mod.test_levels_to_measure(None, args) == [1.0, 2.0, 3.0]
    first = mod.merge_test(None, rows([2, 3], 0.5), args, dict(value=1.0))
    assert first["seed"] == 7 and first["num"] == 10 and first["value"] == 1.0 and "earlier" not in first
    assert mod.test_levels_to_measure(first, args) == [1.0]  # the same starts: only the level it lacks
    both = mod.merge_test(first, rows([1], 0.9), args, dict(value=1.0, eval_s=2.5))
    assert sorted(both["table"]) == [1.0, 2.0, 3.0] and both["added"] == [[1.0]] and both["added_s"] == [2.5]
    assert both["table"][1.0]["per_seed"] == [0.9, 0.9] and both["table"][3.0]["median"] == 0.5
    assert mod.test_levels_to_measure(both, args) == []
    more = mod.parse(["--test-seed", "7", "--test-num", "40", "--test-levels", "1", "2", "3"])
    assert mod.test_levels_to_measure(both, more) == [1.0, 2.0, 3.0]  # other starts: every level again
    again = mod.merge_test(both, rows([1, 2, 3], 0.7), more, dict(value=1.0, learn_s=3.0))
    assert again["num"] == 40 and again["table"][2.0]["per_seed"] == [0.7, 0.7] and "added" not in again
    assert again["earlier"] == [dict(seed=7, num=10, table=both["table"])]  # the 10-start table is kept


def test_paper_protocol_counts_trials_to_first_and_consistent_success():
    from mjx_ballcup.stats import first_and_consistent as f

    assert f([0, 0, 1, 1, 1]) == (3, 3)
    assert f([0, 1, 0, 1, 1]) == (2, 4)  # a relapse: consistent only from the last failure on
    assert f([1, 1, 1]) == (1, 1)
    assert f([0, 1, 0]) == (2, None)  # ends failing: never consistent
    assert f([0, 0, 0]) == (None, None)


@pytest.mark.slow  # compiles phase (a) and phase (b) programs on the C backend (about 1 min here): the long set
def test_paper_protocol_tiny_end_to_end_and_a_rerun_that_skips(tmp_path):
    out = tmp_path / "pp"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/paper_protocol.py"), "--out", str(out), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    a = json.loads((out / "a" / "table.json").read_text())
    assert [v["label"] for v in a["values"]] == ["near (shipped)", "far"] and not a["cells"]
    assert [len(g["first"]) for g in a["phase_a"]] == [2, 2] and all(g["trials"] == 3 for g in a["phase_a"])
    b = json.loads((out / "b" / "table.json").read_text())
    assert [v["label"] for v in b["values"]] == ["paper", "sigma_300", "zero_300"] and b["points"] == [1, 2]
    assert b["start"]["policy"] == "reproduce_a_hand" and {r["coupling"] for r in b["reference"]} == {"tuned_pd"}
    assert {(h["value"], h["trials"]) for h in b["heldout"]} == {(v, t) for v in (0, 1, 2) for t in (4, 8, 12)}
    assert {c["level"] for c in b["cells"]} == {1.0, 2.0}
    from mjx_ballcup import cli

    for study in ("a", "b"):  # each report regenerates from its store alone
        md = (out / study / "report.md").read_text()
        (out / study / "report.md").unlink()
        assert cli.main(["report", str(out / study)]) == 0 and (out / study / "report.md").read_text() == md
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout  # nothing left to run
    assert "success % per seed" not in res.stdout  # nothing left to measure


def test_robust_curriculum_splits_the_iterations_over_its_noise_levels():
    f = _script_module("experiments/robust.py").curriculum_stages
    cur = dict(noise=4.0, curriculum=(2.0, 3.0, 4.0))
    assert f(cur, 15) == [(2.0, 5), (3.0, 5), (4.0, 5)]
    assert f(cur, 16) == [(2.0, 5), (3.0, 5), (4.0, 6)]  # the later stages longer
    assert f(cur, 3) == [(2.0, 1), (3.0, 1), (4.0, 1)]
    assert f(dict(noise=4.0), 15) == [(4.0, 15)]  # no curriculum: one program at the recipe's noise
    with pytest.raises(SystemExit, match="at least 3 iterations, got 2"):
        f(cur, 2)


def test_compare_strategies_report_tables_its_numbers_from_saved_results(tmp_path):
    """comparison.md from hand-made tune.json / test.json / a.json entries: each cell is the saved median (min, max),
    each p the permutation test of the saved per-seed rates, each Holm p the adjustment over the table's family."""
    import re

    import numpy as np

    from mjx_ballcup import stats
    from mjx_ballcup.report import fmt_p

    mod = _script_module("experiments/compare_strategies.py")
    args = mod.parse(["--out", str(tmp_path), "--dev-levels", "4", "5"])

    def entry(hp, value, rates):  # rates: {level: per-seed rates}
        table = {f"{lvl:.1f}": dict(median=float(np.median(r)), min=min(r), max=max(r), per_seed=r)
                 for lvl, r in rates.items()}
        return dict(hp=hp, value=value, trials=4800, seeds=len(rates[4]), wall_s=[30.0] * 2, seed=20261217,
                    num=1000, table=table)
    power = {4: [0.97, 0.95, 0.99, 0.85], 5: [0.93, 0.90, 0.95, 0.77]}
    snes = {4: [0.99, 0.98, 0.99, 0.97], 5: [0.95, 0.94, 0.98, 0.92]}
    cem = {4: [0.92, 0.93, 0.90, 0.84], 5: [0.83, 0.85, 0.80, 0.75]}
    test = dict(tuned_pd=entry("-", 0, {4: [0.91], 5: [0.791]}) | dict(rows=[
        dict(noise_scale=4.0, ci95=[0.891, 0.926]), dict(noise_scale=5.0, ci95=[0.765, 0.815])]),
        power=entry("sigma_scale", 1.0, power), snes=entry("sigma_scale", 1.0, snes),
        cem=entry("sigma_scale", 1.0, cem))
    tune = {"power/1": dict(method="power", hp="sigma_scale", value=1.0, score=0.958),
            "power/2": dict(method="power", hp="sigma_scale", value=2.0, score=0.92, extension=True)}
    mod.report(str(tmp_path), args, tune, test, 4.0)
    text = (tmp_path / "comparison.md").read_text()
    assert "| tuned PD (start) [95 % Wilson] | - | 91.0 [89.1, 92.6] | 79.1 [76.5, 81.5] | - |" in text
    assert "| power | sigma_scale 1 (edge of the values tried) | 96.0 (85.0, 99.0) | 91.5 (77.0, 95.0) | 15 |" in text
    assert "| power | sigma_scale | 2 (beyond the grid) | 92.0 |" in text
    ps = {(m, lvl): stats.permutation_p(r[lvl], power[lvl]) for m, r in (("snes", snes), ("cem", cem))
          for lvl in (4, 5)}
    adj = dict(zip(ps, stats.holm(list(ps.values())), strict=True))
    assert "Holm's adjustment over all 4 comparisons" in text
    for m, r in (("snes", snes), ("cem", cem)):
        row = re.search(rf"^\| {m} \| [+-].*$", text, re.M).group(0)
        want = " | ".join(f"{100 * (np.median(r[lvl]) - np.median(power[lvl])):+.1f}, {fmt_p(ps[m, lvl])}, "
                          f"{fmt_p(adj[m, lvl])}" for lvl in (4, 5))
        assert row == f"| {m} | {want} |", (row, want)
    assert (tmp_path / "learning_curves.png").exists()
    # phase (a): trials to consistent success, p against PoWER and Holm's adjustment over the table's methods
    a_res = dict(sizes=dict(demo="far", samples=8, iterations=30), tune={}, test={
        "power": dict(hp="sigma_scale", value=4.0, consistent=[4, 3, 7, 4], first=[4, 3, 7, 4], seeds=4,
                      wall_s=[8.0]),
        "cmaes": dict(hp="sigma_scale", value=2.0, consistent=[9, 10, 22, None], first=[7, 8, 9, 10], seeds=4,
                      wall_s=[8.0])})
    mod.report_a(str(tmp_path), a_res)
    text = (tmp_path / "comparison.md").read_text()
    p = stats.permutation_p([72, 80, 176, 248], [32, 24, 56, 32])  # a seed never consistent: the budget + 8
    cells = f"| 128 (72, > 240) | 3 of 4 | 68 (56, 80) | {fmt_p(p)}, {fmt_p(p)} | 2.0 |"
    assert f"| cmaes | sigma_scale 2 {cells}" in text  # one comparison: Holm leaves it as it is


def test_compare_strategies_few_rollouts_protocol_sizes_tables_and_one_protocol_per_folder(tmp_path, monkeypatch):
    from mjx_ballcup import config as config_lib
    from mjx_ballcup.strategies import power

    mod = _script_module("experiments/compare_strategies.py")
    base = config_lib.default_config()
    few = mod.parse(["--protocol", "few"])
    assert (few.iterations, few.samples, few.conditions) == (120, 8, 1)  # the batched run's 960 trials, 8 at a time
    ph = mod.phase_config(base, "power", 2.0, few, seeds=2)
    assert (ph.iterations, ph.samples, ph.conditions, ph.noise_scale) == (120, 8, 1, base.phase_b.noise_scale)
    assert isinstance(ph.strategy, power.Config) and ph.strategy.reuse_history and ph.strategy.buffer_size == 10
    assert ph.strategy.sigma == tuple(2.0 * s for s in base.phase_b.strategy.sigma)
    assert mod.phase_config(base, "cem", 0.5, few, seeds=2).strategy.elite_fraction == 0.25
    batched = mod.parse(["--samples", "24", "--conditions", "4", "--iterations", "10"])
    ph = mod.phase_config(base, "power", 1.0, batched, seeds=2)
    assert (ph.samples, ph.conditions, ph.iterations) == (24, 4, 10) and not ph.strategy.reuse_history
    assert mod.parse(["--protocol", "few", "--samples", "4"]).samples == 4  # a flag beats the protocol's size
    assert set(mod.METHODS_FEW) == set(mod.METHODS)  # the same eight methods in both protocols
    # one protocol per folder: a second run of other sizes or the other protocol is refused, the same one is not
    assert mod.hold_phase_b(str(tmp_path), few)["protocol"] == "few"
    assert mod.hold_phase_b(str(tmp_path), mod.parse(["--protocol", "few"])) == mod.hold_phase_b(str(tmp_path), few)
    for other in (batched, mod.parse(["--protocol", "few", "--iterations", "60"])):
        with pytest.raises(SystemExit, match="holds phase \\(b\\) runs of"):
            mod.hold_phase_b(str(tmp_path), other)
    # the folder holds the table's fixed settings: a method's settings edited since is refused, naming it
    held = json.loads((tmp_path / "phase_b.json").read_text())
    assert held["table"]["rwr"] == dict(utility="return", sigma_scale=0.0625)
    monkeypatch.setitem(mod.METHODS_FEW, "cem", (dict(elite_fraction=0.5),) + mod.METHODS_FEW["cem"][1:])
    with pytest.raises(SystemExit, match="other fixed settings: cem {'elite_fraction': 0.25} there, "
                                         "{'elite_fraction': 0.5} now"):
        mod.hold_phase_b(str(tmp_path), few)
    mod.hold_phase_b(str(tmp_path), mod.parse(["--protocol", "few", "--methods", "power"]))  # cem not run: held
    assert json.loads((tmp_path / "phase_b.json").read_text())["table"]["cem"] == dict(elite_fraction=0.25)
    # a folder written before the table was held adopts the current one
    (tmp_path / "phase_b.json").write_text(json.dumps({k: v for k, v in held.items() if k != "table"}))
    mod.hold_phase_b(str(tmp_path), few)
    assert json.loads((tmp_path / "phase_b.json").read_text())["table"]["cem"] == dict(elite_fraction=0.5)


def test_compare_strategies_set_replaces_a_fixed_setting_and_names_a_bad_one():
    from mjx_ballcup import config as config_lib

    mod = _script_module("experiments/compare_strategies.py")
    args = mod.parse(["--protocol", "few"])
    args.settings = mod.parse_settings(["power.reuse_history=false", "power.buffer_size=3", "rwr.utility=rank"],
                                       mod.METHODS_FEW)
    assert args.settings == dict(power=dict(reuse_history=False, buffer_size=3), rwr=dict(utility="rank"))
    base = config_lib.default_config()
    st = mod.phase_config(base, "power", 0.5, args, seeds=2).strategy
    assert (st.reuse_history, st.buffer_size) == (False, 3)
    assert mod.phase_config(base, "rwr", 320.0, args, seeds=2).strategy.utility == "rank"
    assert mod.phase_config(base, "cem", 1.0, args, seeds=2).strategy.elite_fraction == 0.25  # the others as before
    assert mod.phase_config(base, "power", 0.5, args, seeds=2, phase="a").strategy.reuse_history  # phase (b) only
    # a fixed std for a method that sweeps another hyper-parameter: the main job's std times the scale
    args.settings = mod.parse_settings(["rwr.sigma_scale=0.25", "rwr.adapt_std=true"], mod.METHODS_FEW)
    st = mod.phase_config(base, "rwr", 320.0, args, seeds=2).strategy
    assert st.sigma == tuple(0.25 * s for s in base.phase_b.strategy.sigma) and st.adapt_std and st.beta == 320.0
    assert mod.phase_config(base, "cem", 0.5, args, seeds=2).strategy.sigma == tuple(
        0.5 * s for s in base.phase_b.strategy.sigma)
    for bad, says in [("power.reuse_history", "METHOD.FIELD=VALUE"), ("sgd.beta=1", "unknown method 'sgd'"),
                      ("power.no_such=1", "no fixed setting 'no_such'"), ("rwr.beta=5", "beta is swept"),
                      ("rwr.utility=cubic", "refused: rwr: utility must be one of"),
                      ("power.sigma_scale=0.5", "sigma_scale is swept"),
                      ("rwr.sigma_scale=0", "sigma_scale must be a positive finite number"),
                      ("rwr.sigma_scale=true", "sigma_scale must be a positive finite number"),
                      ("rwr.sigma_scale=small", "sigma_scale must be a positive finite number")]:
        with pytest.raises(ValueError, match=says):
            mod.parse_settings([bad], mod.METHODS_FEW)
