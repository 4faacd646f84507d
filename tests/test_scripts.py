"""The experiment and benchmark scripts answer --help, and the cheap ones run end to end at tiny sizes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mjx_ballcup.store import Store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = [
    "experiments/make_demonstration.py",
    "experiments/reproduce.py",
    "experiments/render_video.py",
    "experiments/robust.py",
    "experiments/compare_strategies.py",
    "experiments/paper_protocol.py",
    "experiments/perception.py",
    "experiments/realistic.py",
    "experiments/factors.py",
    "experiments/double_noise.py",
    "benchmarks/rollouts_per_second.py",
    "benchmarks/power_iteration.py",
    "benchmarks/c_backend.py",
    "benchmarks/c_breakdown.py",
    "benchmarks/callback_shard_map_hang.py",
    "benchmarks/jax_39103.py",
    "benchmarks/optimisations.py",
    "benchmarks/strategy_update.py",
    "benchmarks/run_all.py",
    "benchmarks/warm_start.py",
    "benchmarks/main_job.py",
    "benchmarks/cstep.py",
    "benchmarks/ffi_overlap.py",
    "benchmarks/stepenv.py",
    "benchmarks/uncertainty.py",
    "benchmarks/settled.py",
    "experiments/ppo.py",
]


@pytest.mark.parametrize("script", SCRIPTS)
def test_help(script):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and "usage" in out.stdout.lower()


def test_the_settled_rollouts_count_regenerates_from_the_committed_stores(tmp_path):
    """benchmarks/results/settled/ is what benchmarks/settled.py counts in results/ now."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import settled

    settled.main(["--out", str(tmp_path), "--results", os.path.join(ROOT, "results")])
    with open(tmp_path / "settled.json") as f, open(os.path.join(ROOT, "benchmarks/results/settled/settled.json")) as g:
        assert json.load(f)["rows"] == json.load(g)["rows"]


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
        ("experiments/robust.py", ["--studies", "nope"]),
        ("experiments/robust.py", ["--ablation", "curriculum"]),
        ("experiments/compare_strategies.py", ["batched", "--methods", "sgd"]),
        ("experiments/compare_strategies.py", ["nope"]),
        ("experiments/compare_strategies.py", ["few_power_no_history", "--methods", "cem"]),
        ("experiments/paper_protocol.py", ["--studies", "c"]),
        ("experiments/paper_protocol.py", ["--backend", "warp"]),
        ("benchmarks/uncertainty.py", ["--out", "x", "--batch", "0"]),
    ],
)
def test_bad_arguments(script, args):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, script)] + args, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "error" in out.stderr


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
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


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
def test_c_breakdown_tiny_writes_its_rows(tmp_path):
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/c_breakdown.py"), "--out", str(tmp_path),
                          "--batch", "4", "--horizon", "3", "--repeats", "1", "--rounds", "2"], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "round 2/2" in res.stdout
    out = json.loads((tmp_path / "c_breakdown.json").read_text())
    rows = out["rows"]
    assert [r["kind"] for r in rows] == ["open_loop", "host_calls", "closed_loop", "closed_loop_python", "cached",
                                         "open_loop_timed", "closed_loop_timed"]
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
    # every program's rows are in the stores: none runs, none compiles (its run folder is not even read)
    assert res.stdout.count("is stored") == 6 and "success % per seed" not in res.stdout
    assert "compiling" not in res.stdout and "finished earlier" not in res.stdout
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


# run on their own at tiny sizes by the tests of this file; run_all's long-set test leaves them out
_OWN_TESTS = ("c_breakdown", "main_job", "cstep", "stepenv", "uncertainty", "strategy_update", "settled")


def _run_all():
    import importlib.util

    spec = importlib.util.spec_from_file_location("run_all", os.path.join(ROOT, "benchmarks/run_all.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_run_all_knows_every_benchmark_and_sums_up_only_what_this_run_measured(tmp_path):
    """Every script under benchmarks/ that writes results is run by run_all (into the folder its committed results
    have); the summary's end-to-end rows, computed from the committed JSONs, are those files' numbers."""
    import shutil

    ra = _run_all()
    scripts = {v[0] for v in ra.BENCHMARKS.values()}
    checks = {"run_all.py", "jax_39103.py", "callback_shard_map_hang.py", "warm_start.py"}  # no results / main_job's
    assert scripts | checks == {f for f in os.listdir(os.path.join(ROOT, "benchmarks")) if f.endswith(".py")}
    for name, (script, sub, _, _) in ra.BENCHMARKS.items():  # committed where run_all would write them
        assert os.path.exists(os.path.join(ROOT, "benchmarks/results", sub, script.replace(".py", ".json"))), name
    for sub, f in (("main_job", "main_job.json"), ("c_backend", "c_backend.json"),
                   ("c_backend", "power_iteration.json")):
        os.makedirs(tmp_path / sub, exist_ok=True)
        shutil.copy(os.path.join(ROOT, "benchmarks/results", sub, f), tmp_path / sub / f)
    assert ra.end_to_end(str(tmp_path), {}) == []  # nothing ran now: no row from older files
    rows = {q: m for q, m, _ in ra.end_to_end(str(tmp_path), dict(main_job=1, c_backend=1, c_iteration=1))}
    mj = json.loads((tmp_path / "main_job/main_job.json").read_text())
    whole = next(r for r in mj["table"] if r["run"] == "cold" and r["part"] == "whole job (process)")
    job = next(m for q, m in rows.items() if q.startswith("the main job (a fresh process)"))
    assert job.startswith(f"**{whole['ratio']:.2f}x** ({whole['wall_s']:.1f} / {whole['floor_s']:.1f} s)")
    ev = mj["parts"]["evaluation"]["rollouts"] / mj["runs"]["cold"]["evaluation_s"]
    tr = mj["parts"]["phase_b"]["rollouts"] / mj["runs"]["cold"]["phase_b"]["wall_s"]
    assert rows["evaluation against phase (b) rollouts per second (the cold run)"].startswith(f"**{ev / tr:.2f}x**")
    cb = json.loads((tmp_path / "c_backend/c_backend.json").read_text())["rows"]
    it, = [r for r in json.loads((tmp_path / "c_backend/power_iteration.json").read_text())["rows"]
           if r["backend"] == "c"]
    opened = next(r for r in cb if r["kind"] == "open_loop" and r["batch"] == it["batch"])
    sec = it["seconds_median"]
    physics = it["batch"] * it["horizon"] * 5 / opened["env_steps_per_s"]  # its rollouts' steps at the open loop
    ratio = next(m for q, m in rows.items() if q.startswith("one PoWER iteration on the C backend"))
    assert ratio.startswith(f"**{sec / physics:.2f}x**")


@pytest.mark.slow  # compiles the benchmarks' programs but those of _OWN_TESTS (about 4 min on 2 cores): the long set
def test_benchmarks_run_all_quick(tmp_path):
    res = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks/run_all.py"), "--out", str(tmp_path), "--quick", "--skip",
         *_OWN_TESTS], capture_output=True, text=True, timeout=900)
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
    cit, = json.loads((tmp_path / "c_backend/power_iteration.json").read_text())["rows"]  # the C iteration, its folder
    assert cit["backend"] == "c" and cit["batch"] == 4
    for f in ("rollouts_per_second.md", "rollouts_per_second.png", "power_iteration.md", "optimisations.md",
              "c_backend/c_backend.md", "osc_law/osc_law.md", "ffi_overlap/ffi_overlap.md", "summary.md",
              "meta.json"):
        assert (tmp_path / f).exists(), f
    summary = (tmp_path / "summary.md").read_text()
    assert "the C closed loop against the open loop" in summary and "one PoWER iteration on the C backend" in summary
    assert "the main job" not in summary  # not run now: no row from anywhere else
    for name in _OWN_TESTS:
        assert f" {name} " not in summary.split("Wall time of each benchmark:")[1] + " "


@pytest.mark.slow  # compiles a phase-(b) program per method and round (about 10 s each here): the long set
def test_compare_strategies_tiny_end_to_end_and_a_rerun_that_skips(tmp_path):
    """The batched study at tiny sizes for two methods: each method's grid one program (values vmapped), one edge
    round, the test on other seeds; a rerun runs nothing; the report regenerates from the stores alone."""
    root = tmp_path / "cs"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/compare_strategies.py"), "batched", "--root", str(root),
           "--quick", "--methods", "power", "reinforce"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    out = root / "strategies_batched"
    # per method: its grid x 1 tuning seed as one program, one value beyond an edge, the test (2 seeds): 3 each
    assert res.stdout.count("compiled in") == 6, res.stdout[-3000:]
    assert res.stdout.count("1 seed(s) x 3 hyper-parameter values") == 2
    choice = json.loads((out / "choice.json").read_text())
    assert set(choice) == {"power", "reinforce"} and all(len(c["tried"]) == 4 for c in choice.values())
    test = Store.read(str(out / "test")).fixed
    assert [v["label"] for v in test["values"]] == ["power", "reinforce"] and test["seeds"] == [100, 101]
    assert test["test_seed"] == 20_261_217 and test["start"]["policy"] == "reproduce_a_hand"
    assert json.loads((out / "test" / "meta.json").read_text())["physics"] == "c"  # the default physics, CPU
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout, res.stdout[-2000:]  # nothing left to run
    before = (out / "report.md").read_text()
    assert "| power | sigma |" in before and "| reinforce | learning_rate |" in before
    (out / "report.md").unlink()
    from mjx_ballcup import cli

    assert cli.main(["report", str(out)]) == 0 and (out / "report.md").read_text() == before


def _script_module(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], os.path.join(ROOT, path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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


@pytest.mark.slow  # compiles two evaluators on the C backend: the long set
def test_perception_tiny_end_to_end_and_a_rerun_that_measures_nothing(tmp_path):
    out = tmp_path / "perception"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/perception.py"), "--out", str(out), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    t = json.loads((out / "table.json").read_text())
    assert [c["name"] for c in t["conditions"]] == ["simulator", "latency 0 ms", "latency 2 ms"]
    assert t["couplings"] == ["tuned_pd", "learned"] and len(t["cells"]) == 6 and (out / "conditions.png").exists()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "condition '" not in res.stdout  # nothing left to measure


@pytest.mark.slow  # a PD search, a phase (b) and evaluators under the preset on the C backend: the long set
def test_realistic_tiny_retunes_trains_ships_and_a_rerun_measures_nothing(tmp_path):
    root = tmp_path / "rl"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/realistic.py"), "--root", str(root), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    pd = json.loads((root / "realistic_pd" / "pd_search.json").read_text())
    assert pd["task"]["task.camera_rate"] == 60.0 and pd["task"]["task.string_length_std"] == 0.005
    rows = Store.read(str(root / "realistic_final")).rows()
    ev = [r for r in rows if r["kind"] == "eval"]
    assert {r["coupling"] for r in ev} == {"none", "first_guess_pd", "tuned_pd", "hand", "learned"}
    assert {r["num"] for r in ev} == {4}  # level 0 too: the camera and the model draw per start
    store = Store.read(str(root / "realistic_final")).fixed
    assert '"latency": 0.02' in json.dumps(store) and '"damping_std": 0.2' in json.dumps(store)
    shipped = json.loads((root / "policies" / "realistic_tuned_pd.json").read_text())
    gains = shipped["policy_meta"]["gains"]
    assert gains["kp"] == pd["gains"]["kp"] and gains["t_on"] == pd["gains"]["t_on"]
    assert (root / "policies" / "realistic_learned.npz").exists()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout and "success % per seed" not in res.stdout


@pytest.mark.slow  # a PD search, a phase (b) and evaluators under a condition on the C backend: the long set
def test_factors_tiny_retunes_and_trains_under_each_condition_and_a_rerun_measures_only_a_new_one(tmp_path):
    root = tmp_path / "f"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/factors.py"), "--root", str(root), "--quick",
           "--conditions", "camera 30 Hz"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    pd = json.loads((root / "factors_pd" / "camera_30_Hz" / "pd_search.json").read_text())
    assert pd["task"] == {"task.camera_rate": 30.0}
    store = Store.read(str(root / "factors_final"))
    ev = [r for r in store.rows() if r["kind"] == "eval"]
    assert {r["coupling"] for r in ev} == {"none", "first_guess_pd", "tuned_pd", "hand", "learned"}
    assert {r["test_seed"] for r in ev} == {20_261_226}
    (value,) = store.fixed["values"]
    assert value["changes"]["task.camera_rate"] == 30.0 and value["changes"]["primitive.hand_kp"] == pd["gains"]["kp"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout and "success % per seed" not in res.stdout
    res = subprocess.run(cmd[:-1] + ["camera 30 Hz", "string 5 mm"], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    ev2 = [r for r in Store.read(str(root / "factors_final")).rows() if r["kind"] == "eval"]
    assert ev2[:len(ev)] == ev and {r["value"] for r in ev2[len(ev):]} == {1}  # only the new condition measured


@pytest.mark.slow  # a PD search, two phase (b) values and evaluators under the delay on the C backend: the long set
def test_factors_tiny_ablation_learns_under_the_delay_from_its_retuned_pd_on_validation_starts(tmp_path):
    root = tmp_path / "f"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/factors.py"), "--root", str(root), "--quick",
           "--conditions", "latency 40 ms", "--studies", "pd", "ablation"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    pd = json.loads((root / "factors_pd" / "latency_40_ms" / "pd_search.json").read_text())
    store = Store.read(str(root / "factors_ablation"))
    ev = [r for r in store.rows() if r["kind"] == "eval"]
    assert {r["coupling"] for r in ev} == {"hand", "learned"} and {r["test_seed"] for r in ev} == {1_000_003}
    fixed = store.fixed  # every value under the delay, from the gains retuned for it
    assert fixed["base"]["task"]["latency"] == 0.04 and fixed["base"]["primitive"]["hand_kp"] == pd["gains"]["kp"]
    assert [(v["label"], v["changes"]) for v in fixed["values"]] == [
        ("base", {}), ("sigma_half", {"phase_b.strategy.sigma": [0.0, 150.0, 7.5]})]
    assert not (root / "factors_final").exists()


@pytest.mark.slow  # three phase-(b) programs and evaluators on the C backend: the long set
def test_double_noise_tiny_studies_and_a_rerun_measures_nothing(tmp_path):
    root = tmp_path / "dn"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/double_noise.py"), "--root", str(root), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    abl, final = Store.read(str(root / "double_noise_ablation")), Store.read(str(root / "double_noise_final"))
    assert [v["label"] for v in abl.fixed["values"]] == ["base", "noise_6x"] and abl.fixed["seeds"] == [320, 321]
    assert final.fixed["seeds"] == [330, 331] and final.fixed["test_seed"] != abl.fixed["test_seed"]
    assert [v["label"] for v in final.fixed["values"]] == ["main_job", "iterations_40", "kernels_22"]
    assert {r["level"] for r in final.rows() if r["kind"] == "eval"} == {8.0}
    best = Store.read(str(root / "double_noise_restarts"))  # 2 seeds x the best of 4 runs, on other test starts
    assert best.fixed["seeds"] == [340, 341] and best.fixed["test_seed"] not in (final.fixed["test_seed"],
                                                                                  abl.fixed["test_seed"])
    assert sorted(r["seed"] for r in best.rows() if r["kind"] == "restart") == list(range(340, 348))
    assert sum(r["chosen"] for r in best.rows() if r["kind"] == "restart") == 2
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout and "success % per seed" not in res.stdout


@pytest.mark.slow  # a rollout program of its own and offscreen rendering, in a process of its own (mujoco picks
# its OpenGL platform when first imported)
def test_the_video_command_renders_a_shipped_policy_with_readable_labels(tmp_path):
    res = subprocess.run(
        [sys.executable, "-c", "import sys; from mjx_ballcup import cli; sys.exit(cli.main(sys.argv[1:]))", "video",
         "--policy", "robust_learned", "--out", str(tmp_path), "--horizon", "40", "--every", "10", "--width", "64",
         "--height", "48"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    if (tmp_path / "catch_skipped.txt").exists():
        pytest.skip("no OpenGL platform on this machine: " + (tmp_path / "catch_skipped.txt").read_text())
    info = json.loads((tmp_path / "catch.json").read_text())
    assert info["frames"] == 4 and info["fps"] == 10 and info["coupling"] == "learned" and info["physics"] == "c"
    from PIL import Image

    gif = Image.open(tmp_path / "catch.gif")
    assert gif.n_frames == 4 and gif.size == (64, 48)
    strip = np.asarray(Image.open(tmp_path / "catch_strip.png").convert("RGB"))
    assert strip.shape == (48, 4 * 64, 3)
    label = strip[4:20, 4:60].astype(int)  # the first frame's time: light text on a dark outline (antialiased)
    assert (label.min(axis=-1) >= 200).sum() >= 20 and (label.max(axis=-1) <= 40).any()


@pytest.mark.slow
def test_cstep_and_main_job_benchmarks_tiny_write_their_tables(tmp_path):
    """benchmarks/cstep.py finds cstep's final states equal to mujoco.rollout's; benchmarks/main_job.py puts each
    part of a tiny main job beside its floor."""
    import json

    out = tmp_path / "cstep"
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/cstep.py"), "--out", str(out), "--models",
                          "ball_cup", "--batch-sizes", "4", "--steps", "20", "--mjx-steps", "2", "--rounds", "1",
                          "--repeats", "1"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads((out / "cstep.json").read_text())
    assert {r["kind"] for r in data["rows"]} == {"rollout", "rollout_held", "cstep_nstep1", "cstep_nstep10", "mjx"}
    assert len(data["checks"]) == 2 and all(c["final_state_identical"] for c in data["checks"])
    out = tmp_path / "main_job"
    tiny = ["--seeds", "1", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "2",
            "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1"]
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/main_job.py"), "--out", str(out),
                          "--repeats", "1", "--", *tiny], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads((out / "main_job.json").read_text())
    assert data["parts"]["phase_b"]["rollouts"] == 2 * (2 * 2 + 2) and data["parts"]["evaluation"]["rollouts"] == 16
    whole = [r for r in data["table"] if r["part"] == "whole job (process)"]
    assert [r["run"] for r in whole] == ["cold", "warm"] and all(r["ratio"] > 1 for r in whole)


@pytest.mark.slow
def test_stepenv_benchmark_tiny_writes_its_table(tmp_path):
    import json

    out = tmp_path / "stepenv"
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/stepenv.py"), "--out", str(out), "--batch",
                          "2", "--repeats", "1"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    row, = json.loads((out / "stepenv.json").read_text())["rows"]
    assert row["batch"] == 2 and row["env_steps_per_s"] > 0 and row["replayed_steps_per_s"] > 0
    assert "| 2 |" in (out / "stepenv.md").read_text()


@pytest.mark.slow
def test_uncertainty_benchmark_tiny_writes_its_table(tmp_path):
    out = tmp_path / "uncertainty"
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks/uncertainty.py"), "--out", str(out),
                          "--batch", "4", "--repeats", "1"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    row, = json.loads((out / "uncertainty.json").read_text())["rows"]
    assert row["batch"] == 4 and row["nominal_rollouts_per_s"] > 0 and row["drawn_rollouts_per_s"] > 0
    assert row["drawn_torque0_rollouts_per_s"] > 0 and row["ratio_torque0"] == row["nominal_s"] / row["drawn_torque0_s"]
    assert "| 4 |" in (out / "uncertainty.md").read_text()
