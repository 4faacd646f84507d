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
