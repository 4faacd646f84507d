"""What a hostile but fair user tries on the command line and the library, each refused or survived before any work
is done: a folder holding another run, evaluate into a run folder, a demonstration in millimetres, a sigma per
group miscounted, damaged policy files, absurd sizes and seeds, a bad model, a lock that is a folder, a full disk,
a killed run's stale status, a native library cut short, pickle-free process messages, provenance of an install."""

import errno
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mjx_ballcup import cli, policyfile, provenance, runfolder
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib

# no program is compiled here: off the pipeline's worker
pytestmark = pytest.mark.xdist_group("cli_arguments")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--phase-a.iterations", "1", "--phase-b.iterations", "1", "--phase-b.samples", "2", "--evaluation.num", "2"]


def one_line_error(capsys, *fragments):
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err[-2000:]
    for f in fragments:
        assert f in err, err
    return err


@pytest.mark.parametrize("held, phase", [("config.json", "both"), ("status.json", "a"), ("phase_a", "both"),
                                         ("phase_b", "b")])
def test_a_new_run_into_a_folder_holding_a_run_is_refused(tmp_path, capsys, held, phase):
    """Without --resume the checkpoints of the earlier run would be kept (orbax saves no step that is not newer)
    and a later --resume would restore the earlier run under this run's config: refused, nothing written."""
    out = tmp_path / "run"
    out.mkdir()
    (out / held).mkdir() if held.startswith("phase") else (out / held).write_text("{}")
    before = sorted(os.listdir(out))
    assert cli.main(["learn", "--out", str(out), "--phase", phase] + TINY) == 2
    one_line_error(capsys, "holds a run", held, "--resume continues it")
    assert sorted(p for p in os.listdir(out) if p != ".lock") == before


def test_evaluate_refuses_another_commands_folder_and_an_unwritable_one_before_the_work(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(run), "--num", "2"]) == 2
    one_line_error(capsys, "another command's folder", "config.json")
    assert sorted(os.listdir(run)) == ["config.json"]  # no meta.json, no eval.json written over the run's
    (tmp_path / "file").write_text("x")
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(tmp_path / "file" / "e")]) == 2
    one_line_error(capsys, "cannot be written")


def test_evaluate_refuses_more_starts_than_memory_holds_before_making_its_folder(tmp_path, capsys):
    out = tmp_path / "e"
    assert cli.main(["evaluate", "--policy", "robust_learned", "--out", str(out), "--num", str(10**11)]) == 2
    one_line_error(capsys, f"--num {10**11} needs at least", "GiB per level, more than half of this machine's")
    assert not out.exists()
    from mjx_ballcup import config as config_lib
    from mjx_ballcup import evaluation

    with pytest.raises(config_lib.ConfigError, match="--num 100000000000 needs"):  # the Python front door too
        evaluation.evaluate("robust_learned", num=10**11)


def _demo_copy(tmp_path, name, **change):
    demo = demo_lib.load(None)
    arrays = dict(time=demo.time, cup=demo.cup, ball=demo.ball) | change
    path = tmp_path / f"{name}.npz"
    np.savez(path, meta=json.dumps(demo.meta), **arrays)
    return str(path)


@pytest.mark.parametrize("name, change, message", [
    ("mm", lambda d: dict(cup=d.cup * 1000, ball=d.ball * 1000), "millimetres"),
    ("huge", lambda d: dict(cup=d.cup * 1e30), "beyond 5 m"),
    ("text", lambda d: dict(time=d.time.astype(str)), "must be real numbers"),
])
def test_a_demonstration_in_other_units_or_of_text_is_refused_when_loaded(tmp_path, capsys, name, change, message):
    path = _demo_copy(tmp_path, name, **change(demo_lib.load(None)))
    with pytest.raises(Exception, match=message) as info:
        demo_lib.load(path)
    assert type(info.value).__name__ == "DemonstrationError"
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--task.demonstration", path] + TINY) == 2
    one_line_error(capsys, message)
    assert not (tmp_path / "r" / "phase_a").exists()  # phase (a) never started


@pytest.mark.parametrize("sigma", [["1"], ["0", "300"], ["0", "300", "15", "1"]])
def test_a_sigma_per_group_with_another_count_is_refused(tmp_path, capsys, sigma):
    """Three groups (w, kappa, delta): 1, 2 or 4 numbers were mis-assigned (0 300 gave delta 300)."""
    with pytest.raises(config_lib.ConfigError, match="phase_b.strategy.sigma takes 3 numbers"):
        config_lib.override(config_lib.default_config(), {"phase_b.strategy.sigma": tuple(map(float, sigma))})
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--phase-b.strategy.sigma", *sigma] + TINY) == 2
    one_line_error(capsys, "phase_b.strategy.sigma takes 3 numbers, one per parameter group (w, kappa, delta)")


def _policy_copy(tmp_path, name, config=None, **arrays):
    with np.load(policyfile.shipped("robust_learned")) as f:
        data = {k: f[k] for k in f.files}
    if config:
        data["config"] = json.dumps(json.loads(str(data["config"])) | config)
    data |= {k: v(data[k]) for k, v in arrays.items()}
    path = tmp_path / f"{name}.npz"
    np.savez(path, **data)
    return str(path)


@pytest.mark.parametrize("name, config, arrays, message", [
    ("dt_negative", dict(control_dt=-0.01), {}, "control_dt must be a positive number"),
    ("substeps", dict(substeps=0), {}, "substeps must be a whole number >= 1"),
    ("substeps_float", dict(substeps=1.5), {}, "substeps must be a whole number >= 1"),
    ("cup_shape", None, {"cup.w": lambda a: a[:-1]}, "cup.w has shape"),
    ("tau_shape", None, {"ybar.tau": lambda a: np.stack([a, a])}, "ybar.tau has shape"),
    ("complex", None, {"weights.kappa": lambda a: a.astype(np.complex64)}, "must hold real numbers"),
])
def test_damaged_policy_files_are_one_line(tmp_path, capsys, name, config, arrays, message):
    path = _policy_copy(tmp_path, name, config, **arrays)
    with pytest.raises(policyfile.PolicyFileError, match=message):
        policyfile.load_policy(path)
    assert cli.main(["evaluate", "--policy", path, "--out", str(tmp_path / "e"), "--num", "2"]) == 2
    one_line_error(capsys, message)


def test_a_control_period_that_is_no_multiple_of_the_timestep_is_refused(tmp_path, capsys):
    """0.0137 s rounded to 7 physics steps would run the primitive at 0.0137 s and the arm at 0.014 s."""
    path = _policy_copy(tmp_path, "dt", dict(control_dt=0.0137))
    assert cli.main(["evaluate", "--policy", path, "--out", str(tmp_path / "e"), "--num", "2"]) == 2
    one_line_error(capsys, "control_dt 0.0137 s", "whole multiple of the model's timestep")
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--rollout.control-dt", "0.0137"] + TINY) == 2
    one_line_error(capsys, "control_dt 0.0137 s")


@pytest.mark.parametrize("extra, message", [
    (["--seed", "99999999999999999999"], "seed must be in 0 .."),
    (["--seeds", "3", "--seed", str(2**31 - 2)], "seed must be in 0 .."),
    (["--evaluation.seed", "-1"], "evaluation.seed must be in 0 .."),
    (["--evaluation.num", "1000000000"], "--evaluation.num 1000000000 needs at least"),
    (["--phase-b.samples", "100000000"], "--phase-b.samples x --phase-b.conditions x --seeds"),
])
def test_absurd_sizes_and_seeds_are_refused_before_the_work(tmp_path, capsys, extra, message):
    assert cli.main(["learn", "--out", str(tmp_path / "r")] + TINY + extra) == 2
    one_line_error(capsys, message)
    assert not (tmp_path / "r" / "config.json").exists()


def test_a_bad_model_a_lock_that_is_a_folder_and_a_tiny_teacher_population_are_one_line(tmp_path, capsys):
    xml = tmp_path / "bad.xml"
    xml.write_text("<mujoco><worldbody><body></mujoco>")
    assert cli.main(["learn", "--out", str(tmp_path / "x"), "--task.xml", str(xml)] + TINY) == 2
    one_line_error(capsys, "could not load the Ball-in-a-Cup model", "--task.xml")
    (tmp_path / "l" / ".lock").mkdir(parents=True)
    assert cli.main(["learn", "--out", str(tmp_path / "l")] + TINY) == 2
    one_line_error(capsys, "cannot be the run folder's lock file")
    assert cli.main(["make-demo", "--out", str(tmp_path / "d.npz"), "--population", "4"]) == 2
    one_line_error(capsys, "--population (4) must be at least the search's elite (40)")


def test_a_full_disk_is_one_line_and_leaves_no_half_written_file(tmp_path, capsys, monkeypatch):
    path = tmp_path / "summary.json"
    runfolder.write_json(str(path), {"kept": 1})

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(os, "fsync", full)  # the disk fills while the temporary file is being written
    with pytest.raises(OSError):
        runfolder.write_json(str(path), {"new": 2})
    with pytest.raises(OSError):
        config_lib.save(config_lib.default_config(), str(tmp_path / "config.json"))
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"kept": 1} and sorted(os.listdir(tmp_path)) == ["summary.json"]
    monkeypatch.setattr(cli, "cmd_report", full)
    assert cli.main(["report", str(tmp_path)]) == 2
    one_line_error(capsys, "No space left on device")


def test_a_killed_runs_status_reads_as_stopped_and_a_live_one_as_running(tmp_path):
    out = str(tmp_path)
    runfolder.set_status(out, "running", phase="a")
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["pid"] == os.getpid() and "host" in status
    assert runfolder.read_status(out)["state"] == "stopped"  # no process holds the folder's lock: killed
    with runfolder.folder_lock(out):
        assert runfolder.read_status(out)["state"] == "running"
    runfolder.set_status(out, "finished")
    assert runfolder.read_status(out)["state"] == "finished"
    (tmp_path / "status.json").write_text("{cut")
    assert runfolder.read_status(out) == {}  # damaged: no state, rewritten by the next writer
    with pytest.raises(runfolder.RunFolderError, match="status.json is damaged"):  # a reader is told which file
        runfolder.read_json(str(tmp_path / "status.json"))
    runfolder.set_status(out, "running")
    assert json.loads((tmp_path / "status.json").read_text())["state"] == "running"


def test_a_native_library_cut_short_or_foreign_is_built_again(tmp_path, monkeypatch):
    """Loading a truncated library ends the process with SIGBUS: the checksum beside it is checked first."""
    from mjx_ballcup.physics import c_ffi

    path = tmp_path / "libmjx_ballcup_c_step.so"
    path.write_bytes(b"\x7fELF" + b"\x00" * 100)
    (tmp_path / "libmjx_ballcup_c_step.so.sha256").write_text(c_ffi._sha256(str(path)))
    assert c_ffi._verified(str(path))
    path.write_bytes(b"\x7fELF" + b"\x00" * 10)  # cut short
    with pytest.warns(UserWarning, match="does not match its checksum"):
        assert not c_ffi._verified(str(path))
    assert not path.exists()  # removed: library_path builds it again
    path.write_bytes(b"")  # empty, no checksum
    with pytest.warns(UserWarning):
        assert not c_ffi._verified(str(path))


def test_process_messages_carry_arrays_and_plain_values_never_pickles():
    from mjx_ballcup import distributed

    payload = ("ok", 7, dict(strategy={"['mean']": np.arange(4, dtype=np.float32)},
                             key=np.array([1, 2], np.uint32), metrics={}), {"a": 1.5, "b": None})
    raw = distributed._encode(payload).tobytes()
    got = distributed._decode(raw)
    assert got[:2] == ["ok", 7] and got[3] == {"a": 1.5, "b": None}
    np.testing.assert_array_equal(got[2]["strategy"]["['mean']"], payload[2]["strategy"]["['mean']"])
    assert got[2]["key"].dtype == np.uint32
    with np.load(__import__("io").BytesIO(raw), allow_pickle=False) as f:  # plain arrays: loads without pickle
        assert set(f.files) == {"header", "a0", "a1"}
    with pytest.raises(TypeError, match="sends no"):
        distributed._encode(("ok", object()))


def test_the_coordinator_listens_on_the_address_given(monkeypatch):
    import jax

    from mjx_ballcup import _xla, distributed

    seen = {}
    monkeypatch.setattr(_xla, "backend_initialised", lambda: False)
    monkeypatch.setattr(jax.config, "update", lambda *a: None)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: seen.update(k))
    distributed.initialize("127.0.0.1:12355", 2, 0)
    assert seen["coordinator_bind_address"] == "127.0.0.1:12355"

    def refuse(*a, **k):
        raise RuntimeError("DEADLINE_EXCEEDED: Barrier timed out\nmany more lines")

    monkeypatch.setattr(jax.distributed, "initialize", refuse)
    with pytest.raises(distributed.DistributedError, match="could not join at 127.0.0.1:12355 within 300 s"):
        distributed.initialize("127.0.0.1:12355", 2, 1)


def test_provenance_names_only_the_packages_own_checkout_and_takes_no_lock(tmp_path):
    """A copy of the package inside another repository (a virtual environment in a project) records no commit of
    that repository; in the checkout, reading the commit leaves git's index untouched."""
    other = tmp_path / "project"
    pkg = other / "venv" / "site-packages" / "mjx_ballcup"
    pkg.mkdir(parents=True)
    (pkg / "provenance.py").write_text(open(provenance.__file__).read())
    (pkg / "__init__.py").write_text("")
    (pkg / "runfolder.py").write_text("")
    (pkg.parent / "pyproject.toml").write_text('[project]\nname = "mjx_ballcup"\n')  # not the checkout's top
    git = lambda *a: subprocess.run(["git", "-C", str(other), *a], capture_output=True, text=True)  # noqa: E731
    if git("init", "-q").returncode != 0:
        pytest.skip("no git")
    git("-c", "user.name=x", "-c", "user.email=x@x", "commit", "-q", "--allow-empty", "-m", "x")
    code = "import sys; sys.path.insert(0, sys.argv[1]); import mjx_ballcup.provenance as p; print(p._git_commit())"
    res = subprocess.run([sys.executable, "-c", code, str(pkg.parent)], capture_output=True, text=True)
    assert res.stdout.strip() == "None", res.stderr[-2000:]
    if os.path.isdir(os.path.join(ROOT, ".git")):
        index = os.path.join(ROOT, ".git", "index")
        before = os.stat(index).st_mtime_ns if os.path.exists(index) else None
        commit = provenance._git_commit()
        assert commit and len(commit.split("+")[0]) == 40
        assert (os.stat(index).st_mtime_ns if os.path.exists(index) else None) == before
