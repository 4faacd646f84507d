"""One run over two processes (jax.distributed on localhost, gloo collectives, one device each) gives the same
numbers as one process with two devices: the same programs run on the same shards. Long set (three runs)."""

import csv
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from test_cli import TINY as _TINY

from mjx_ballcup import cli, distributed

# MJX physics, whose batch splits over the processes' devices (C MuJoCo: one device per process, tested below)
TINY = _TINY + ["--task.backend", "mjx"]

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _two_processes(out, *extra, timeout=900, tiny=TINY, returncode=0):
    port = _free_port()
    cmd = [sys.executable, "-m", "mjx_ballcup", "learn", "--out", str(out), "--checkpoint-every", "1",
           "--host-devices", "1", "--num-processes", "2", "--coordinator", f"localhost:{port}", *tiny, *extra]
    procs = [subprocess.Popen(cmd + ["--process-id", str(k)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for k in range(2)]
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=timeout)[0])
    finally:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == returncode, log[-3000:]
    return logs


def _numbers(folder):
    """Every array of every .npz and every metric except the wall-clock, of a run folder (not its subfolders)."""
    arrays = {}
    for root in ("phase_a", "phase_b"):
        for name in sorted(os.listdir(folder / root)):
            if name.endswith(".npz"):
                with np.load(folder / root / name) as z:
                    arrays |= {f"{root}/{name}:{k}": z[k] for k in z.files if z[k].dtype.kind in "fiub"}
        with open(folder / root / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        for name in sorted(set(rows[0]) - {"wall_s"}):  # by name: a resumed run rewrites the columns' order
            arrays[f"{root}/metrics:{name}"] = np.array([float(r[name]) for r in rows])
    arrays["eval"] = np.array([r["successes"] for r in json.loads((folder / "eval.json").read_text())["rows"]])
    return arrays


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist") / "one"
    assert cli.main(["learn", "--out", str(out), "--checkpoint-every", "1"] + TINY) == 0  # 2 host devices
    return out


def test_two_processes_equal_one_process_and_resume_bit_for_bit(one_process, tmp_path, cut_run):
    out = tmp_path / "two"
    logs = _two_processes(out)
    ref = _numbers(one_process)
    assert ref["eval"].size == 8 and len(ref) > 20  # 4 couplings x 2 levels
    _assert_same(_numbers(out), ref)  # process 0's folder
    _assert_same(_numbers(out / "process_1"), ref)  # process 1 wrote the same run into its own folder
    meta = json.loads((out / "process_1" / "meta.json").read_text())
    assert meta["process"] == dict(index=1, count=2) and len(meta["devices"]) == 2
    assert "learned coupling, held-out success" in logs[0]

    cut = cut_run(out, tmp_path / "cut")
    logs = _two_processes(cut, "--resume")
    assert "resumed from iteration 1" in logs[0] and "resumed from iteration 1" in logs[1]
    _assert_same(_numbers(cut), ref)
    _assert_same(_numbers(cut / "process_1"), ref)


def test_one_seed_split_over_two_processes_equals_one_process(tmp_path):
    """One seed: the batch of rollouts is split over the processes, and the update gathers it (gloo collectives
    inside the compiled step)."""
    one = ["--seeds", "1"]
    assert cli.main(["learn", "--out", str(tmp_path / "one"), "--checkpoint-every", "1"] + TINY + one) == 0
    _two_processes(tmp_path / "two", *one)
    ref = _numbers(tmp_path / "one")
    _assert_same(_numbers(tmp_path / "two"), ref)
    _assert_same(_numbers(tmp_path / "two" / "process_1"), ref)


@pytest.mark.parametrize("args, message", [
    (["--num-processes", "2", "--process-id", "2", "--coordinator", "localhost:1"], "--process-id must be in 0 .. 1"),
    (["--num-processes", "2", "--coordinator", "nohost"], "--coordinator must be host:port"),
    (["--num-processes", "2"], "--coordinator must be host:port"),
    (["--process-id", "1"], "--process-id must be in 0 .. 0"),
])
def test_bad_multi_process_settings_are_named(args, message, tmp_path, capsys):
    assert cli.main(["learn", "--out", str(tmp_path / "x")] + args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_c_physics_over_two_processes_is_one_process_to_float32_rounding(tmp_path):
    """C MuJoCo over two processes (one JAX device each, the native engine on each process's own threads): one
    seed's batch split over the processes. Both processes hold the same numbers bit for bit. Against one process
    stepping the whole batch on one device the numbers are not bit for bit: the control law's float32 arithmetic is
    compiled for the per-device batch, and XLA rounds a batch of n differently from a batch of 2n (one process shows
    the same by evaluating one batch whole and in halves, below). Over this two-iteration run every array and metric
    stays within 1e-3 relative of the one-process run, the phase (a) policy is the same, and so are the held-out
    success counts; over a long run the difference grows as any float32 rounding does in contact dynamics."""
    c, one = _TINY + ["--task.backend", "c"], ["--seeds", "1"]
    assert cli.main(["learn", "--out", str(tmp_path / "one"), "--checkpoint-every", "1"] + c + one) == 0
    logs = _two_processes(tmp_path / "two", *one, tiny=c)
    assert json.loads((tmp_path / "two" / "config.json").read_text())["task"]["backend"] == "c"
    assert "learned coupling, held-out success" in logs[0]
    two = _numbers(tmp_path / "two")
    _assert_same(_numbers(tmp_path / "two" / "process_1"), two)
    ref = _numbers(tmp_path / "one")
    assert two.keys() == ref.keys()
    for k in ref:
        exact = k.startswith("phase_a/policy") or k == "eval"
        np.testing.assert_allclose(two[k], ref[k], rtol=0 if exact else 1e-3, atol=0, err_msg=k)

    from mjx_ballcup import env as env_lib
    from mjx_ballcup import evaluation, policyfile

    coupled, params = policyfile.load_policy(str(tmp_path / "one" / "phase_b" / "policy.npz"))[:2]
    ev = evaluation.make_evaluator(env_lib.load(), coupled, backend="c")
    keys, task = evaluation.start_keys(8, 5), env_lib.noise(4.0)
    whole = np.asarray(ev(params, keys, task).ret)
    halves = np.concatenate([np.asarray(ev(params, k, task).ret) for k in (keys[:4], keys[4:])])
    np.testing.assert_allclose(halves, whole, rtol=1e-3, atol=0)


def test_c_physics_over_processes_with_several_devices_each_is_refused(tmp_path):
    """Each process's C physics runs from one JAX device: with two each, every process would run the whole
    program; both stop, naming the flag, before writing anything."""
    logs = _two_processes(tmp_path / "c", "--task.backend", "c", "--host-devices", "2", tiny=_TINY, returncode=2,
                          timeout=300)
    for log in logs:
        assert "task.backend c splits over the 2 processes with one JAX device per process" in log, log[-2000:]
        assert "--host-devices 1, not 2" in log
    assert not (tmp_path / "c").exists()


def test_processes_given_different_configs_stop_naming_the_difference(tmp_path):
    """Every process runs the same command: one given another --seed would learn a policy of neither seed; each
    process compares its config with process 0's before any work and stops naming the field."""
    port = _free_port()
    cmd = [sys.executable, "-m", "mjx_ballcup", "learn", "--out", str(tmp_path / "x"), "--host-devices", "1",
           "--num-processes", "2", "--coordinator", f"localhost:{port}", *TINY]
    procs = [subprocess.Popen(cmd + ["--process-id", str(k), "--seed", str(k)], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for k in range(2)]
    try:
        logs = [p.communicate(timeout=300)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 2, log[-3000:]
        assert "the processes were given different configs: process(es) [1] differ from process 0" in log, log[-2000:]
        assert "Traceback" not in log
    assert "here in seed" in logs[1]
    assert not (tmp_path / "x" / "phase_a").exists()


def test_a_lone_process_says_what_it_waits_for(tmp_path):
    port = _free_port()
    p = subprocess.Popen([sys.executable, "-m", "mjx_ballcup", "learn", "--out", str(tmp_path / "x"),
                          "--num-processes", "2", "--process-id", "0", "--coordinator", f"localhost:{port}", *TINY],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
    finally:
        p.kill()
        p.communicate()
    assert line.startswith(f"process 0 of 2: joining at localhost:{port}, waiting up to 300 s for the other 1"), line


def test_one_process_helpers_are_plain():
    import jax.numpy as jnp

    assert distributed.process_count() == 1 and distributed.run_folder("runs/x") == "runs/x"
    x = {"a": jnp.arange(3.0)}
    np.testing.assert_array_equal(distributed.to_host(x)["a"], np.arange(3.0))
    assert distributed.replicate(x, None) is x
    distributed.barrier()  # nothing to wait for
