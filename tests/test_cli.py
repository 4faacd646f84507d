"""The command line end to end with tiny sizes (the same programs as the README's Python example, so they
compile once per test session), resume through the CLI bit for bit, config round trips, argument errors."""

import csv
import json
import os
import shutil

import numpy as np
import pytest

from mjx_ballcup import cli, cli_flags
from mjx_ballcup import config as config_lib

# one worker runs these files in order, so the README example reuses the programs the CLI test compiled
pytestmark = pytest.mark.xdist_group("pipeline")


# tiny sizes shared with tests/test_front_door.py (the same compiled programs)
TINY = ["--seeds", "2", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "2",
        "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1", "2",
        "--phase-b.strategy.time-varying", "--phase-b.strategy.adapt-variance", "--phase-b.strategy.sigma-floor", "0.3"]
TINY_CHANGES = {"seeds": 2, "phase_a.iterations": 2, "phase_b.iterations": 2, "phase_b.samples": 2,
                "phase_b.conditions": 2, "evaluation.num": 4, "evaluation.noise_scales": (1.0, 2.0),
                "phase_b.strategy.time_varying": True, "phase_b.strategy.adapt_variance": True,
                "phase_b.strategy.sigma_floor": 0.3}


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1"] + TINY) == 0
    return out


def test_learn_writes_a_complete_run_folder(learned, capsys):
    out = learned
    summary = json.loads((out / "summary.json").read_text())
    assert summary["phase_a"]["trials"] == 2 and summary["phase_b"]["trials"] == 8
    for f in ("config.json", "meta.json", "status.json", "imitation.json", "eval.json", "phase_a/policy.npz",
              "phase_a/policy_seed1.npz", "phase_b/policy_seed1.npz",
              "phase_a/metrics.csv", "phase_a/nominal.npz", "phase_b/policy.npz", "phase_b/metrics.csv"):
        assert (out / f).exists(), f
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "finished" and status["finished_phases"] == ["a", "b", "eval"]
    meta = json.loads((out / "meta.json").read_text())
    for k in ("version", "git_commit", "jax", "mujoco", "mujoco_mjx", "xla_flags", "devices", "date", "command"):
        assert k in meta, k
    assert "xla_cpu_use_fusion_emitters=false" in meta["xla_flags"] and len(meta["devices"]) == 2
    # no absolute paths inside the run folder's JSON files
    for f in ("config.json", "summary.json", "eval.json", "status.json"):
        assert str(out) not in (out / f).read_text(), f
    # the config reloads into exactly the config the flags asked for
    cfg = config_lib.load(str(out / "config.json"))
    assert cfg.phase_b.samples == 2 and cfg.evaluation.noise_scales == (1.0, 2.0)
    # ... with "auto" physics written as the backend it stood for: C MuJoCo on this CPU
    assert cfg == config_lib.override(config_lib.default_config(), TINY_CHANGES | {"task.backend": "c"})
    assert config_lib.default_config().task.backend == "auto"
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert {(r["coupling"], r["noise_scale"]) for r in rows} == {(c, s) for s in (1.0, 2.0) for c in (
        "none", "first_guess_pd", "tuned_pd", "learned")}
    with open(out / "phase_b" / "metrics.csv") as f:
        m = list(csv.DictReader(f))
    assert [(int(r["trials"]), int(r["seed"])) for r in m] == [(4, 0), (4, 1), (8, 0), (8, 1)]
    assert "all_zero" in m[0] and "wall_s" in m[0]
    # the time-varying update and variance adaptation ran in phase b: sigma shrank, never below the floor
    scale = [float(r["mean_sigma_scale"]) for r in m]
    assert all(0.3 - 1e-6 <= x <= 1.0 for x in scale) and min(scale) < 1.0
    # seeds are a vmap: seed 1's coupling differs from seed 0's; the default phase (b) learns the coupling only
    a0, a1 = np.load(out / "phase_b" / "policy.npz"), np.load(out / "phase_b" / "policy_seed1.npz")
    assert not np.array_equal(a0["weights.kappa"], a1["weights.kappa"])
    b0 = np.load(out / "phase_a" / "policy.npz")
    assert np.array_equal(a0["weights.w"], b0["weights.w"])  # w frozen (sigma_w = 0)


def test_resume_through_the_cli_is_bit_identical(learned, tmp_path, capsys, cut_run):
    """Cut a finished run back to its phase-(b) checkpoint after iteration 1, as if killed there, and resume."""
    out = cut_run(learned, tmp_path / "cut")
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1", "--resume"] + TINY) == 0
    printed = capsys.readouterr().out
    assert "phase (a): finished earlier, skipped" in printed and "resumed from iteration 1" in printed
    a, b = np.load(learned / "phase_b" / "policy.npz"), np.load(out / "phase_b" / "policy.npz")
    for k in a.files:
        if "." in k:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (out / "phase_b" / "metrics.csv").read_text().count("\n") == 5  # header + 2 iterations x 2 seeds
    # resuming with other settings is refused, naming the difference
    assert cli.main(["learn", "--out", str(out), "--resume", "--seed", "5"] + TINY) == 2
    assert "seed: 0 -> 5" in capsys.readouterr().err


def test_resume_survives_an_empty_checkpoint_damaged_records_and_a_lost_policy(learned, tmp_path, capsys, cut_run):
    """An empty newest checkpoint folder (a kill as orbax made it) is passed over for the intact one before it;
    damaged status.json / meta.json / summary.json are reported and rebuilt; a finished phase whose policy.npz is
    gone is written again from its final checkpoint; every invocation stays in meta.json; the same numbers."""
    def same_policies(out):
        for phase in ("phase_a", "phase_b"):
            a, b = np.load(learned / phase / "policy.npz"), np.load(out / phase / "policy.npz")
            for k in a.files:
                if "." in k:
                    np.testing.assert_array_equal(a[k], b[k], err_msg=f"{phase} {k}")
        assert json.loads((out / "eval.json").read_text())["rows"] == json.loads(
            (learned / "eval.json").read_text())["rows"]

    out = cut_run(learned, tmp_path / "empty")
    (out / "phase_b" / "checkpoints" / "2").mkdir()
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1", "--resume"] + TINY) == 0
    assert "resumed from iteration 1" in capsys.readouterr().out
    same_policies(out)
    runs = json.loads((out / "meta.json").read_text())["invocations"]
    assert [r["stages"] for r in runs] == [["both"], ["both", "resume"]]
    for name in ("status.json", "meta.json", "summary.json"):
        out = tmp_path / name.split(".")[0]
        shutil.copytree(learned, out)
        (out / name).write_text('{"cut short')
        assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1", "--resume"] + TINY) == 0, name
        assert f"{name} is damaged" in capsys.readouterr().out
        same_policies(out)
        assert json.loads((out / "status.json").read_text())["state"] == "finished"
    out = tmp_path / "lost"
    shutil.copytree(learned, out)
    os.remove(out / "phase_a" / "policy.npz")
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1", "--resume"] + TINY) == 0
    assert "phase (a) finished, but its policy.npz is missing" in capsys.readouterr().out
    same_policies(out)


def test_evaluate_plot_and_config_file(learned, tmp_path, capsys):
    ev = tmp_path / "eval"
    assert cli.main(["evaluate", "--policy", str(learned / "phase_b" / "policy.npz"), "--out", str(ev), "--num", "4",
                     "--noise-scale", "1", "2", "--coupling", "none", "learned"]) == 0
    got = json.loads((ev / "eval.json").read_text())["rows"]
    assert [r["coupling"] for r in got] == ["none", "none", "learned", "learned"] and all(r["n"] == 4 for r in got)
    # the same starts as the run's own evaluation of the learned coupling
    run_rows = {(r["coupling"], r["noise_scale"]): r["successes"] for r in
                json.loads((learned / "eval.json").read_text())["rows"]}
    assert all(run_rows[("learned", r["noise_scale"])] == r["successes"] for r in got if r["coupling"] == "learned")
    assert (ev / "meta.json").exists()
    assert cli.main(["plot", "--run", str(learned)]) == 0
    assert (learned / "phase_a" / "learning_curve.png").exists() and (learned / "phase_b" / "learning_curve.png").exists()
    # --config FILE plus overrides
    args = cli.build_parser().parse_args(["learn", "--out", "x", "--config", str(learned / "config.json"),
                                          "--phase-b.strategy.name", "cem", "--phase-b.strategy.elite-fraction", "0.2"])
    cfg = cli.config_from_args(args)
    assert cfg.phase_b.strategy.name == "cem" and cfg.phase_b.strategy.elite_fraction == 0.2
    assert cfg.phase_b.strategy.sigma == config_lib.default_config().phase_b.strategy.sigma  # from the file
    assert cfg.phase_b.samples == 2 and cfg.seeds == 2


@pytest.mark.slow  # compiles a rollout program of its own (about 45 s here) that no other test shares: the long set
@pytest.mark.xdist_group("rollout_cli")  # shares no program with the pipeline tests: free to run on the other worker
def test_rollout_command_writes_its_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["rollout", "--out", str(out), "--batch", "2", "--horizon", "10", "--noise-scale", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch"] == 2 and summary["horizon"] == 10 and summary["diverged"] == 0
    assert summary["env_steps_per_s"] > 0 and summary["cup_tilt_max_deg"] < 5
    data = np.load(out / "trajectories.npz")
    assert data["cup_pos"].shape == (2, 10, 3) and data["ball_pos"].shape == (2, 10, 3)
    assert (out / "paths.png").stat().st_size > 1000 and (out / "meta.json").exists()
    assert "env-steps/s" in capsys.readouterr().out


@pytest.mark.xdist_group("shipped_eval")  # on the other worker, early: it compiles the same evaluation program as
# the pipeline fixture's run (the persistent cache then serves the fixture)
def test_evaluate_the_shipped_learned_policy(tmp_path, capsys):
    """The shipped learned coupling on 4 held-out starts per level: all caught at 1x and 2x, where the same primitive
    without coupling catches none of them."""
    out = tmp_path / "shipped"
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(out), "--num", "4",
                     "--noise-scale", "1", "2"]) == 0  # the default rows: none, first-guess PD, tuned PD, learned
    rows = {(r["coupling"], r["noise_scale"]): r["successes"] for r in
            json.loads((out / "eval.json").read_text())["rows"]}
    assert rows.keys() == {(c, s) for c in ("none", "first_guess_pd", "tuned_pd", "learned") for s in (1.0, 2.0)}
    assert {k: v for k, v in rows.items() if k[0] != "first_guess_pd"} == {
        ("none", 1.0): 0, ("none", 2.0): 0, ("tuned_pd", 1.0): 4, ("tuned_pd", 2.0): 4, ("learned", 1.0): 4,
        ("learned", 2.0): 4}
    assert "learned  noise x2" in capsys.readouterr().out


@pytest.mark.slow
def test_evaluate_takes_a_presets_task_and_flags_over_it(tmp_path):
    """evaluate --preset realistic: the preset's camera and drawn model, a --task.* flag over them, recorded in
    eval.json; a preset that does not exist is one line and exit 2."""
    out = tmp_path / "real"
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(out), "--num", "4", "--noise-scale", "4",
                     "--coupling", "learned", "--preset", "realistic", "--task.latency", "0.03"]) == 0
    task = json.loads((out / "eval.json").read_text())["task"]
    assert task["latency"] == 0.03 and task["string_length_std"] == config_lib.REALISTIC["string_length_std"]
    assert task["camera_rate"] == config_lib.REALISTIC["camera_rate"]
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(tmp_path / "x"), "--preset", "nope"]) == 2


@pytest.mark.xdist_group("cli_arguments")  # no program of the pipeline: off its worker
def test_learn_help_shows_every_default(capsys):
    with pytest.raises(SystemExit):
        cli.main(["learn", "--help"])
    text = capsys.readouterr().out
    for path, (value, _) in config_lib.leaves(config_lib.default_config()).items():
        assert cli_flags.flag_name(path) in text, path
    samples = config_lib.default_config().phase_b.samples
    assert "--phase-b.samples" in text and f"default: {samples}" in text and "[cem]" in text


@pytest.mark.xdist_group("cli_arguments")  # no program of the pipeline: off its worker
@pytest.mark.parametrize("argv, message", [
    (["rollout", "--out", "x", "--batch", "0"], "must be >= 1"),
    (["rollout", "--out", "x", "--batch", "two"], "whole number"),
    (["rollout", "--out", "x", "--noise-scale", "-1"], ">= 0"),
    (["rollout", "--out", "x", "--noise-scale", "nan"], ">= 0"),
    (["rollout", "--out", "x", "--policy", "dance"], "invalid choice"),
    (["learn", "--out", "x", "--phase-b.samples", "many"], "whole number"),
    (["learn", "--out", "x", "--phase-b.strategy.name", "nope"],
         "--phase-b.strategy.name: unknown strategy 'nope'; known: power, cem, cmaes, snes, pibb, reinforce, enac, rwr, "
         "evosax"),
    (["learn", "--out", "x", "--task.alpha", "inf"], "finite"),
    (["rollout"], "--out"),
    ([], "command"),
])
def test_bad_arguments_get_a_clear_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.xdist_group("cli_arguments")  # no program of the pipeline: off its worker
@pytest.mark.parametrize("extra, message", [
    (["--primitive.num-kernels", "5", "--primitive.num-coupling-kernels", "6"], "num_coupling_kernels"),
    (["--phase-b.strategy.adapt-variance", "--phase-b.samples", "1"], "samples >= 2"),
    (["--phase-a.strategy.elite-fraction", "0.2"], "for strategy 'power'"),
    (["--rollout.horizon", "1"], "horizon must be at least 2"),
    (["--preset", "nope"], "unknown preset"),
    (["--resume"], "no run to resume"),
    (["--task.demonstration", "/nonexistent/demo.npz"], "no demonstration file"),
])
def test_learn_errors_are_one_line(extra, message, tmp_path, capsys):
    assert cli.main(["learn", "--out", str(tmp_path / "r")] + extra) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.xdist_group("cli_arguments")  # no program of the pipeline: off its worker
def test_other_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["evaluate", "--policy", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "e")]) == 2
    assert "no policy file" in capsys.readouterr().err
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    assert cli.main(["evaluate", "--policy", str(truncated), "--out", str(tmp_path / "e")]) == 2
    assert "not a readable policy file" in capsys.readouterr().err
    assert cli.main(["plot", "--run", str(tmp_path)]) == 2
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert cli.main(["learn", "--out", str(a_file)]) == 2
    assert "is a file" in capsys.readouterr().err
    bad_cfg = tmp_path / "bad.json"
    bad_cfg.write_text('{"phase_b": {"samples": "many"}}')
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--config", str(bad_cfg)]) == 2
    assert "phase_b.samples must be a whole number" in capsys.readouterr().err


def test_a_run_is_extended_by_asking_for_more_iterations_on_resume(learned, tmp_path, capsys):
    """Phase (b) 2 -> 3 iterations on --resume continues from its last checkpoint and ends bit for bit where a run
    started with 3 does; more phase (a) iterations after phase (b) are refused."""
    longer = [a if a != "2" or TINY[i - 1] != "--phase-b.iterations" else "3" for i, a in enumerate(TINY)]
    assert longer != TINY
    ext = tmp_path / "extended"
    shutil.copytree(learned, ext)
    assert cli.main(["learn", "--out", str(ext), "--checkpoint-every", "1", "--resume"] + longer) == 0
    printed = capsys.readouterr().out
    assert "extending the run: phase_b.iterations 3" in printed and "resumed from iteration 2" in printed
    fresh = tmp_path / "fresh"
    assert cli.main(["learn", "--out", str(fresh), "--checkpoint-every", "1"] + longer) == 0
    a, b = np.load(fresh / "phase_b" / "policy.npz"), np.load(ext / "phase_b" / "policy.npz")
    for k in a.files:
        if "." in k:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert json.loads((ext / "eval.json").read_text())["rows"] == json.loads((fresh / "eval.json").read_text())["rows"]
    assert config_lib.load(str(ext / "config.json")).phase_b.iterations == 3
    more_a = [a if a != "2" or longer[i - 1] != "--phase-a.iterations" else "3" for i, a in enumerate(longer)]
    assert cli.main(["learn", "--out", str(ext), "--resume"] + more_a) == 2
    assert "after phase (b) started" in capsys.readouterr().err


def test_resume_before_the_first_checkpoint_starts_the_phase_again(learned, tmp_path, capsys):
    """Killed during phase (b)'s first checkpoint write (its folder empty): --resume runs phase (b) from 0."""
    out = tmp_path / "early"
    shutil.copytree(learned, out)
    shutil.rmtree(out / "phase_b" / "checkpoints")
    (out / "phase_b" / "checkpoints").mkdir()
    os.remove(out / "phase_b" / "policy.npz")
    status = json.loads((out / "status.json").read_text())
    (out / "status.json").write_text(json.dumps(status | dict(state="running", finished_phases=["a"])))
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1", "--resume"] + TINY) == 0
    assert "no checkpoint was written yet" in capsys.readouterr().out
    a, b = np.load(learned / "phase_b" / "policy.npz"), np.load(out / "phase_b" / "policy.npz")
    for k in a.files:
        if "." in k:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
