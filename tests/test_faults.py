"""Faults a run folder meets: a second writer, a killed holder."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from mjx_ballcup import cli, experiment

HOLD = """
import sys, time
from mjx_ballcup import experiment
with experiment.folder_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


def _holder(folder):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_writer_is_refused_with_one_line_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "run"
    p = _holder(out)
    try:
        assert cli.main(["learn", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use by another process" in err[0] and f"pid {p.pid}" in err[0], err
        assert not (out / "config.json").exists()  # the refused writer wrote nothing
        with pytest.raises(experiment.RunFolderError, match=f"pid {p.pid}"):
            with experiment.folder_lock(str(out)):
                pass
    finally:
        p.kill()
        p.wait()


def test_a_killed_holder_leaves_no_lock(tmp_path):
    out = tmp_path / "run"
    p = _holder(out)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (out / experiment.LOCK_FILE).exists()  # the stale file stays, the kernel dropped the lock
    t0 = time.perf_counter()
    with experiment.folder_lock(str(out)):
        pass
    assert time.perf_counter() - t0 < 5


POLICY = os.path.join(os.path.dirname(__file__), "..", "results", "robust", "policy_tuned_pd.npz")


def _edited_policy(tmp_path, field, change):
    import numpy as np

    with np.load(POLICY) as f:
        arrays = {k: f[k] for k in f.files}
    arrays[field] = change(np.asarray(arrays[field]))
    path = tmp_path / f"bad_{field}.npz"
    np.savez(path, **arrays)
    return str(path)


@pytest.mark.parametrize("field, change, message", [
    ("weights.w", lambda v: v * 1e4, "weights.w has a weight of 1.67e+07"),
    ("weights.kappa", lambda v: v + 1e30, "weights.kappa has a weight of 1e+30"),
    ("cup.tau", lambda v: v * 0, "cup.tau = 0.0 must be > 0"),
    ("ybar.tau", lambda v: -v, "ybar.tau = -0.502"),
    ("cup.goal", lambda v: v + 100, "cup.goal reaches 101 m"),
])
def test_absurd_policies_are_refused_at_load_with_one_line(tmp_path, capsys, field, change, message):
    path = _edited_policy(tmp_path, field, change)
    with pytest.raises(experiment.PolicyFileError, match=re.escape(message)):
        experiment.load_policy(path)
    assert cli.main(["evaluate", "--policy", path, "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_the_shipped_policies_pass_the_check():
    for path in (POLICY, POLICY.replace("policy_tuned_pd", "round1/policy_learned"),
                 os.path.join(os.path.dirname(POLICY), "..", "reproduce", "policy_a_hand.npz")):
        experiment.load_policy(path)


def _cut(src, dst, fraction=0.5, garbage=False):
    data = open(src, "rb").read()
    with open(dst, "wb") as f:
        f.write(os.urandom(len(data)) if garbage else data[: int(len(data) * fraction)])
    return str(dst)


@pytest.mark.parametrize("garbage", [False, True], ids=["truncated", "random-bytes"])
def test_truncated_or_random_policy_and_demonstration_files_are_one_line(tmp_path, capsys, garbage):
    from mjx_ballcup import demonstration

    pol = _cut(POLICY, tmp_path / "p.npz", garbage=garbage)
    assert cli.main(["evaluate", "--policy", pol, "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "not a readable policy file" in err and pol in err and err.count("\n") == 1, err
    assert "allow_pickle" not in err  # numpy's advice to load it unsafely is not passed on
    demo_src = str(demonstration.resources.files("mjx_ballcup") / "data" / demonstration.DATA_FILE)
    demo = _cut(demo_src, tmp_path / "d.npz", garbage=garbage)
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--task.demonstration", demo]) == 2
    err = capsys.readouterr().err
    assert "not a readable demonstration file" in err and demo in err and err.count("\n") == 1, err
    assert "Traceback" not in err
