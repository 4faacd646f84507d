"""The command line end to end with tiny sizes, and its argument errors."""

import json

import numpy as np
import pytest

from mjx_ballcup import cli


def test_rollout_command_writes_its_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["rollout", "--out", str(out), "--batch", "2", "--horizon", "10", "--noise-scale", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch"] == 2 and summary["horizon"] == 10 and summary["diverged"] == 0
    assert summary["env_steps_per_s"] > 0 and summary["cup_tilt_max_deg"] < 5
    data = np.load(out / "trajectories.npz")
    assert data["cup_pos"].shape == (2, 10, 3) and data["ball_pos"].shape == (2, 10, 3)
    assert (out / "paths.png").stat().st_size > 1000
    assert "env-steps/s" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["rollout", "--out", "x", "--batch", "0"], "must be >= 1"),
    (["rollout", "--out", "x", "--batch", "two"], "whole number"),
    (["rollout", "--out", "x", "--noise-scale", "-1"], ">= 0"),
    (["rollout", "--out", "x", "--noise-scale", "nan"], ">= 0"),
    (["rollout", "--out", "x", "--policy", "dance"], "invalid choice"),
    (["rollout"], "--out"),
    ([], "command"),
])
def test_bad_arguments_get_a_clear_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_learn_evaluate_plot_end_to_end_with_tiny_sizes(tmp_path, capsys):
    out = tmp_path / "learn"
    common = ["--out", str(out), "--iterations-a", "2", "--samples-a", "1", "--iterations-b", "2",
              "--samples-b", "2", "--conditions-b", "2", "--checkpoint-every", "1", "--time-varying",
              "--adapt-variance-b", "--sigma-floor", "0.3"]
    assert cli.main(["learn", "--phase", "both"] + common) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["phase_a"]["trials"] == 2 and summary["phase_b"]["trials"] == 8
    # the time-varying update and variance adaptation ran in phase b: sigma shrank, never below the floor
    import csv

    with open(out / "phase_b" / "metrics.csv") as f:
        scale = [float(r["sigma_scale"]) for r in csv.DictReader(f)]
    assert len(scale) == 2 and all(0.3 - 1e-6 <= x <= 1.0 for x in scale) and min(scale) < 1.0
    for f in ("config.json", "phase_a/policy.npz", "phase_a/metrics.csv", "phase_b/policy.npz", "phase_b/metrics.csv"):
        assert (out / f).exists(), f
    printed = capsys.readouterr().out
    assert "rollouts/s" in printed and "iter    2/2" in printed
    # resuming a finished run changes nothing; resuming with other settings is refused
    assert cli.main(["learn", "--phase", "b", "--resume"] + common) == 0
    assert cli.main(["learn", "--phase", "b", "--resume", "--seed", "5"] + common) == 2
    assert "differ" in capsys.readouterr().err
    ev = tmp_path / "eval"
    assert cli.main(["evaluate", "--policy", str(out / "phase_b" / "policy.npz"), "--out", str(ev), "--num", "4",
                     "--noise-scale", "1", "--coupling", "none", "learned"]) == 0
    rows = json.loads((ev / "eval.json").read_text())["rows"]
    assert [r["coupling"] for r in rows] == ["none", "learned"] and all(r["n"] == 4 for r in rows)
    assert cli.main(["plot", "--run", str(out)]) == 0
    assert (out / "learning_curve_a.png").exists() and (out / "learning_curve_b.png").exists()


def test_learn_and_evaluate_errors(tmp_path, capsys):
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--kernels", "5", "--coupling-kernels", "6"]) == 2
    assert "must not exceed" in capsys.readouterr().err
    assert cli.main(["learn", "--out", str(tmp_path / "r2"), "--resume"]) == 2
    assert "no run to resume" in capsys.readouterr().err
    assert cli.main(["evaluate", "--policy", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "e")]) == 2
    assert "no policy file" in capsys.readouterr().err
    assert cli.main(["learn", "--out", str(tmp_path / "r3"), "--demo", str(tmp_path / "nodemo.npz")]) == 2
    assert "no demonstration file" in capsys.readouterr().err
    assert cli.main(["plot", "--run", str(tmp_path)]) == 2
    assert cli.main(["learn", "--out", str(tmp_path / "r4"), "--adapt-variance-b", "--samples-b", "1"]) == 2
    assert "--samples-b >= 2" in capsys.readouterr().err
