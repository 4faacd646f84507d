"""Faults a run folder meets: a second writer, a killed holder, absurd and corrupt input files, SIGKILL at any
point (inside a checkpoint write too), resume on another device count."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from mjx_ballcup import build, cli, phase_run, policyfile, provenance, runfolder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

HOLD = """
import sys, time
from mjx_ballcup import runfolder
with runfolder.folder_lock(sys.argv[1]):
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
        with pytest.raises(runfolder.RunFolderError, match=f"pid {p.pid}"):
            with runfolder.folder_lock(str(out)):
                pass
    finally:
        p.kill()
        p.wait()


def test_a_killed_holder_leaves_no_lock(tmp_path):
    out = tmp_path / "run"
    p = _holder(out)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (out / runfolder.LOCK_FILE).exists()  # the stale file stays, the kernel dropped the lock
    t0 = time.perf_counter()
    with runfolder.folder_lock(str(out)):
        pass
    assert time.perf_counter() - t0 < 5


POLICY = policyfile.shipped("robust_tuned_pd")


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
    with pytest.raises(policyfile.PolicyFileError, match=re.escape(message)):
        policyfile.load_policy(path)
    assert cli.main(["evaluate", "--policy", path, "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_the_shipped_policies_pass_the_check():
    for name in policyfile.SHIPPED:
        policyfile.load_policy(policyfile.shipped(name))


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


TINY_RUN = ["--seeds", "1", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "2",
            "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1"]


KILL_IN_CHECKPOINT = """
import os, signal, sys
from orbax.checkpoint._src.path import atomicity
where, target = sys.argv[1], sys.argv[2]  # "create" or "finalize"; the checkpoint folder, e.g. phase_b/checkpoints/1
cls = atomicity.AtomicRenameTemporaryPath
real = getattr(cls, where)

async def hooked(self, *a, **k):
    hit = str(self.get_final()).endswith(target)
    if hit and where == "finalize":  # every file of the checkpoint written, nothing committed
        os.kill(os.getpid(), signal.SIGKILL)
    out = await real(self, *a, **k)
    if hit:  # "create": the temporary folder made, no array written
        os.kill(os.getpid(), signal.SIGKILL)
    return out

setattr(cls, where, hooked)
from mjx_ballcup import cli
sys.exit(cli.main(sys.argv[3:]))
"""


def _cli(*args, devices, kill_in=None):
    """``learn`` in a fresh process; ``kill_in=(where, "phase_b/checkpoints/1")`` SIGKILLs it inside that write."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    head = [sys.executable, "-c", KILL_IN_CHECKPOINT, *kill_in] if kill_in else [sys.executable, "-m", "mjx_ballcup"]
    return subprocess.run([*head, *args, "--host-devices", str(devices)], env=env, capture_output=True, text=True,
                          timeout=900)


def _weights(folder):
    import numpy as np

    with np.load(folder / "phase_b" / "policy.npz") as z:
        return {k: z[k] for k in z.files if "." in k}


@pytest.mark.slow
def test_kill_9_anywhere_then_resume_equals_the_uninterrupted_run_and_resumes_on_another_device_count(tmp_path):
    """SIGKILL inside a checkpoint write (its folder made, or every file written but not committed: orbax's own
    temporary-path steps, hooked in the child process) and between iterations; ``--resume`` on the same device count
    ends bit for bit on the uninterrupted run's policy. Resumed on 1 host device (the run started on 2), it goes on
    from the checkpoint, says so, and ends as close to the 2-device run as an uninterrupted 1-device run is: the
    checkpoint holds host arrays (restored exactly, tests/test_train.py), but a program compiled for another batch
    per device rounds differently in the last bits, and 2 s of ball flight per rollout and the returns' ranking
    amplify that (measured: 1.3e-5 of the largest kappa, 2.4e-5 of the largest delta, for both).

    Kill points (a) and (b) are deterministic: the child process hooks orbax's temporary-path steps
    (``AtomicRenameTemporaryPath.create`` / ``.finalize``) and SIGKILLs itself inside the named checkpoint's write."""
    import numpy as np

    run = ["learn", "--checkpoint-every", "1", *TINY_RUN]
    full = tmp_path / "full"
    r = _cli(*run, "--out", str(full), devices=2)
    assert r.returncode == 0, r.stderr[-2000:]
    ref = _weights(full)
    # (a) inside phase (a)'s second write, its temporary folder just made: resume from phase (a)'s checkpoint 1
    # (b) every file of phase (b)'s first checkpoint written, not committed: phase (b) starts again
    for name, where, target, said in [("a", "create", "phase_a/checkpoints/2", "resumed from iteration 1"),
                                      ("b", "finalize", "phase_b/checkpoints/1", "no checkpoint was written yet")]:
        cut = tmp_path / f"cut_{name}"
        r = _cli(*run, "--out", str(cut), devices=2, kill_in=(where, target))
        assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr[-2000:])
        assert not (cut / "eval.json").exists() and not (cut / target).exists()
        r = _cli(*run, "--out", str(cut), "--resume", devices=2)
        assert r.returncode == 0, r.stderr[-2000:]
        assert said in r.stdout, r.stdout[-3000:]
        got = _weights(cut)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"kill point {name}: {k}")
    # (c) SIGKILL between iterations of phase (b), resumed on one host device
    cut = tmp_path / "cut_c"
    p = subprocess.Popen([sys.executable, "-m", "mjx_ballcup", *run, "--out", str(cut), "--host-devices", "2"],
                         stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    in_b = False
    for line in p.stdout:
        in_b = in_b or line.startswith("phase (b):")
        if in_b and "iter    1/2" in line:
            break
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not (cut / "eval.json").exists()
    r = _cli(*run, "--out", str(cut), "--resume", devices=1)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "resuming on 1 host device(s), the run started on 2" in r.stdout, r.stdout[-3000:]
    one = tmp_path / "one"
    r = _cli(*run, "--out", str(one), devices=1)
    assert r.returncode == 0, r.stderr[-2000:]
    got, other = _weights(cut), _weights(one)
    for k in ref:
        scale = np.abs(ref[k]).max() + 1e-6
        d_resumed, d_other = np.abs(got[k] - ref[k]).max() / scale, np.abs(other[k] - ref[k]).max() / scale
        print(f"{k}: resumed on 1 device {d_resumed:.2e}, uninterrupted on 1 device {d_other:.2e} (relative max)")
        assert d_resumed <= max(2 * d_other, 1e-6), (k, d_resumed, d_other)


def test_metrics_appended_after_a_resume_go_under_their_own_columns(tmp_path):
    """A history restored from a checkpoint comes back with its metrics in another order (orbax sorts the keys)
    than a fresh iteration's row: the rows appended after a resume are written in the file's column order."""
    import csv

    import numpy as np

    path = str(tmp_path / "metrics.csv")
    fresh = {"mean_return": np.array([0.25, 0.5]), "success_rate": np.array([1.0, 0.0]), "wall_s": np.array(2.0)}
    restored = {k: [fresh[k]] for k in sorted(fresh, reverse=True)}  # another order than the row's
    w = runfolder.MetricsWriter(path, trials_per_iteration=4, seeds=2)
    w.rewrite(restored)
    w.append(1, fresh)
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert [(r["iteration"], r["seed"], r["mean_return"], r["success_rate"]) for r in rows] == [
        ("1", "0", "0.25", "1.0"), ("1", "1", "0.5", "0.0"), ("2", "0", "0.25", "1.0"), ("2", "1", "0.5", "0.0")]
    with pytest.raises(ValueError, match="do not fit"):
        w.append(2, {"mean_return": np.array([0.0, 0.0]), "wall_s": np.array(1.0)})


def test_a_finished_program_of_several_seeds_not_from_zero_reads_back_per_seed(tmp_path):
    """run_program's rerun-skip reads a finished phase back: its metrics.csv's seed column is the seed's index
    (0, 1, ...) whatever the program's first seed (the comparison's test runs start at seed 100)."""
    import shutil

    import numpy as np

    folder = tmp_path / "phase_b"
    folder.mkdir()
    for name in ("policy.npz", "policy_seed101.npz"):
        shutil.copy(policyfile.shipped("reproduce_a_hand"), folder / name)
    w = runfolder.MetricsWriter(str(folder / "metrics.csv"), trials_per_iteration=4, seeds=2)
    for it in range(3):
        w.append(it, {"success_rate": np.array([0.1 * it, 0.5 + 0.1 * it]), "wall_s": np.array(1.0)})
    res = phase_run.load_phase_result(str(tmp_path), "b", seeds=2, seed=100)
    np.testing.assert_allclose(res.metrics["success_rate"], [[0.0, 0.5], [0.1, 0.6], [0.2, 0.7]])
    assert len(res.all_params) == 2


def test_an_experiment_folder_refuses_results_of_another_physics(tmp_path):
    out = str(tmp_path)
    provenance.record_invocation(out, ["a"], physics="c")
    provenance.record_invocation(out, ["b"], physics="c")  # the same physics: recorded again
    with pytest.raises(runfolder.RunFolderError, match="'c' physics and this run's is 'mjx'"):
        provenance.record_invocation(out, ["b"], physics="mjx")
    meta = runfolder.read_json(os.path.join(out, "meta.json"))
    assert meta["physics"] == "c" and len(meta["invocations"]) == 2


def test_each_invocation_of_an_experiment_folder_names_its_host(tmp_path, monkeypatch):
    """A study resumed on another host: the top-level machine fields are the last host's, and each invocation keeps
    the CPU it ran on (float32 results round differently with other vector instructions)."""
    out = str(tmp_path)
    for cpu, features in (("CPU one", "avx2"), ("CPU two", "avx512")):
        monkeypatch.setattr(provenance, "_cpu_model", lambda cpu=cpu: cpu)
        monkeypatch.setattr(provenance, "cpu_features", lambda features=features: features)
        provenance.record_invocation(out, ["sweep"], physics="c")
    meta = runfolder.read_json(os.path.join(out, "meta.json"))
    assert [(i["processor"], i["cpu_features"]) for i in meta["invocations"]] == [("CPU one", "avx2"),
                                                                                  ("CPU two", "avx512")]
    assert (meta["processor"], meta["cpu_features"]) == ("CPU two", "avx512")


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
def test_a_hyper_parameter_sweep_is_one_program_whose_runs_equal_separate_programs(tmp_path, env):
    """run_sweep: 2 values x 2 seeds as ONE vmapped program (the hyper-parameters batched with the states) give,
    per value, the policies and metrics of that value's own program of 2 seeds; a rerun reads it back; phases
    that differ in more than traced numbers are refused."""
    import dataclasses

    import numpy as np

    from mjx_ballcup import config as config_lib
    from mjx_ballcup import coupling
    from mjx_ballcup.strategies import power

    coupled, params_a, _ = policyfile.load_policy("reproduce_a_hand")
    base = config_lib.override(config_lib.default_config(), {"task.backend": "c", "seeds": 2})
    start = coupling.hand_tuned(coupled, params_a.primitive, params_a.weights.w, **build.hand_gains(base))
    phases = [dataclasses.replace(base.phase_b, iterations=2, samples=2, conditions=1, chunk_size=8,
                                  strategy=power.Config(sigma=(0.0, 300.0 * k, 15.0 * k), buffer_size=4))
              for k in (1.0, 0.5)]
    logs = []
    swept = phase_run.sweep_in_folder(str(tmp_path / "sweep"), base, "b", phases, env, coupled, start,
                                 params_a.primitive, log=logs.append)
    assert sum("compiled in" in m for m in logs) == 1 and any("x 2 hyper-parameter values" in m for m in logs)
    for ph, got in zip(phases, swept):
        own = phase_run.run_in_folder(str(tmp_path / f"own_{ph.strategy.sigma[1]:g}"),
                                     dataclasses.replace(base, phase_b=ph), "b", env, coupled, start,
                                     params_a.primitive, log=lambda m: None)
        # the same numbers up to float32 rounding: the law is float32 and a vmapped program rounds otherwise than a
        # single one; the ball's contacts carry that to ~1e-4 relative in a near-zero return (measured: 9.5437e-7
        # against 9.5447e-7, every success the same), and PoWER's weights normalise the returns, so the updates
        # agree to 1e-4 of the exploration std (measured: 4.4e-5 of it, 0.013 in a kappa of 357)
        for a, b in zip(got.all_params, own.all_params):
            np.testing.assert_allclose(np.asarray(a.weights.kappa), np.asarray(b.weights.kappa), rtol=0,
                                       atol=1e-4 * ph.strategy.sigma[1])
        np.testing.assert_array_equal(got.metrics["success_rate"], own.metrics["success_rate"])
        for k in ("mean_return", "mean_policy_return", "success_rate"):
            assert got.metrics[k].shape == (2, 2)
            np.testing.assert_allclose(got.metrics[k], own.metrics[k], rtol=1e-4, atol=1e-6)
    assert not np.allclose(np.asarray(swept[0].all_params[0].weights.kappa),
                           np.asarray(swept[1].all_params[0].weights.kappa))  # the values differ
    again = phase_run.sweep_in_folder(str(tmp_path / "sweep"), base, "b", phases, env, coupled, start,
                                 params_a.primitive, log=logs.append)
    assert "finished earlier" in logs[-1]
    np.testing.assert_array_equal(np.asarray(again[1].all_params[1].weights.kappa),
                                  np.asarray(swept[1].all_params[1].weights.kappa))
    with pytest.raises(ValueError, match="samples differs"):
        phase_run.check_sweep([phases[0], dataclasses.replace(phases[1], samples=3)])


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_and_sigterm_stop_with_one_line_and_a_resumable_status(tmp_path, sig, code):
    """Ctrl-C (a traceback of 17-42 frames before) and a scheduler's SIGTERM (status.json left 'running') mid phase
    (b): one line, the exit status of the signal, status.json 'interrupted'; --resume then finishes the run."""
    out = tmp_path / "run"
    # phase (b) long enough that the signal lands inside it whatever the machine's load (its programs may come from
    # the compilation cache, and the tiny run's last iteration and evaluation then take milliseconds)
    sizes = [*TINY_RUN, "--phase-b.iterations", "60"]
    run = ["learn", "--checkpoint-every", "1", *sizes, "--out", str(out), "--host-devices", "1"]
    # the signals' default handling in the child: a job started in the background by a non-interactive shell
    # inherits SIGINT ignored, and Python then keeps it ignored (the test would measure its launcher)
    p = subprocess.Popen([sys.executable, "-m", "mjx_ballcup", *run], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                         preexec_fn=lambda: (signal.signal(signal.SIGINT, signal.SIG_DFL),
                                             signal.signal(signal.SIGTERM, signal.SIG_DFL)))
    in_b = False
    for line in p.stdout:
        in_b = in_b or line.startswith("phase (b):")
        if in_b and "iter    1/60" in line:
            break
    p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    lines = [x for x in err.splitlines() if not x.startswith("WARNING") and "absl" not in x]
    assert p.returncode == code, err[-3000:]
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: interrupted"), err[-3000:]
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "interrupted" and status["finished_phases"] == ["a"]
    r = _cli("learn", "--checkpoint-every", "1", *sizes, "--out", str(out), "--resume", devices=1)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "status.json").read_text())["state"] == "finished"
