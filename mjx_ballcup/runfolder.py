"""Run folders on disk: JSON written atomically, one writer per folder (an OS lock), ``status.json``, and a phase's
``metrics.csv`` appended every iteration.

Layout of the main job's run folder (:func:`mjx_ballcup.pipeline.run`; paths inside are relative):

  config.json                 the Config (``config.load`` reads it back into an equal Config)
  meta.json                   provenance (:mod:`mjx_ballcup.provenance`), every invocation of the folder
  status.json                 running / finished / failed / interrupted, the phase and iteration reached, the
                              writer's pid and host (:func:`read_status`: a killed run reads as stopped)
  imitation.json              the imitated primitive's first nominal attempt
  phase_a/, phase_b/          metrics.csv (appended every iteration; a seed column with seeds > 1),
                              checkpoints/, policy.npz (policy_seedK.npz for every seed K with seeds > 1);
                              phase_a/nominal.npz, the nominal rollout ybar is fitted to
  eval.json                   held-out success of the final policy (none / PD / learned coupling) per noise level
  summary.json                trials, success, timings; the invocation's wall-clock and peak memory
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import json
import os
import sys
import time

import numpy as np


def write_json(path: str, obj) -> None:
    """Write JSON atomically (a reader never sees half a file)."""
    write_text(path, json.dumps(obj, indent=1) + "\n")


def write_text(path: str, text: str) -> None:
    """Write ``text`` atomically (a reader never sees half a file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, an interrupt: no half-written temporary left behind
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def check_writable(folder: str, refuse: tuple[str, ...] = ()) -> None:
    """Create ``folder`` and check that files can be written into it, before any work is done there; refuse a
    folder holding one of ``refuse`` (another command's folder: a run's config.json, a study's rows.jsonl)."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise RunFolderError(f"--out {folder!r} is a file, not a folder")
    held = [n for n in refuse if os.path.exists(os.path.join(folder, n))]
    if held:
        raise RunFolderError(f"--out {folder!r} is another command's folder (it holds {', '.join(held)}): give a "
                             "folder of its own")
    try:
        os.makedirs(folder, exist_ok=True)
        probe = os.path.join(folder, f".write_test{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as exc:
        raise RunFolderError(f"--out {folder!r} cannot be written: {exc.strerror or exc}") from None


def read_json(path: str, default=None, *, damaged=None):
    """The JSON file at ``path`` (``default`` where there is none). A damaged file (not JSON, or not readable as
    text) raises :class:`RunFolderError` naming it, or, with ``damaged`` (a log function), is reported there and
    read as ``default``: for the files a run rebuilds (its status, its provenance)."""
    if not os.path.exists(path):
        return default
    try:
        with open(path) as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError) as exc:
        if damaged is None:
            raise RunFolderError(f"{path} is damaged ({type(exc).__name__}: {str(exc)[:80]}); restore it or delete "
                                 "it") from None
        damaged(f"warning: {path} is damaged ({type(exc).__name__}); rebuilt")
        return default



class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (nothing to resume, another config, another writer)."""



LOCK_FILE = ".lock"



@contextlib.contextmanager
def folder_lock(folder: str):
    """Hold an exclusive OS lock (``flock``) on ``folder/.lock`` for the block: one writer per run folder.

    The lock belongs to the open file, so the kernel releases it when the holder exits in any way (kill -9
    included): a stale ``.lock`` file of a dead process locks nothing. The file names its holder (pid, host, start
    time, command) for the message a second writer gets.
    """
    import fcntl
    import socket

    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, LOCK_FILE)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RunFolderError(f"{path} cannot be the run folder's lock file ({exc.strerror or exc}): remove it, or "
                             "use another --out") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
            except (ValueError, UnicodeDecodeError):
                holder = {}
            who = ", ".join(f"{k} {holder[k]}" for k in ("pid", "host", "since") if k in holder) or "unknown"
            raise RunFolderError(f"run folder {folder!r} is in use by another process ({who}); wait for it to "
                                 "finish or use another --out") from None
        info = json.dumps(dict(pid=os.getpid(), host=socket.gethostname(),
                               since=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                               command=sys.argv[:8])).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, info, 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor drops the lock



def set_status(out: str, state: str, **fields) -> None:
    """``out/status.json``: the state, when, and which process (pid, host) wrote it (see :func:`read_status`)."""
    import socket

    old = read_json(os.path.join(out, "status.json"), {}, damaged=lambda m: None) or {}
    write_json(os.path.join(out, "status.json"), old | dict(state=state, updated=time.time(), pid=os.getpid(),
                                                            host=socket.gethostname()) | fields)


def read_status(out: str) -> dict:
    """``out/status.json`` as a reader should take it: a state 'running' whose folder lock no process holds (its
    process was killed: SIGKILL, a lost machine) reads as 'stopped'; --resume continues such a run."""
    import fcntl

    status = read_json(os.path.join(out, "status.json"), {}, damaged=lambda m: None) or {}
    if status.get("state") != "running":
        return status
    try:
        fd = os.open(os.path.join(out, LOCK_FILE), os.O_RDONLY)
    except OSError:
        return status | dict(state="stopped")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return status  # held: the run is alive
    finally:
        os.close(fd)  # (a lock taken here is dropped with the descriptor)
    return status | dict(state="stopped")



class MetricsWriter:
    """metrics.csv of a phase, appended every iteration (one row per seed with seeds > 1)."""

    def __init__(self, path: str, trials_per_iteration: int, seeds: int):
        self.path, self.per, self.seeds = path, trials_per_iteration, seeds
        self.fields = None

    def _rows(self, it: int, row: dict):
        keys = [k for k in row if k != "wall_s"]
        for s in range(self.seeds):
            vals = [float(np.asarray(row[k]).reshape(-1)[s]) for k in keys]
            yield ([it + 1, (it + 1) * self.per] + ([s] if self.seeds > 1 else []) + vals
                   + [float(row.get("wall_s", float("nan")))])

    def header(self, row_keys) -> list[str]:
        keys = [k for k in row_keys if k != "wall_s"]
        return ["iteration", "trials"] + (["seed"] if self.seeds > 1 else []) + keys + ["wall_s"]

    def rewrite(self, history: dict):
        """The file anew from a history of metrics (as restored from a checkpoint)."""
        n = len(next(iter(history.values()))) if history else 0
        with open(self.path, "w", newline="") as f:
            w = csv.writer(f)
            if n:
                w.writerow(self.header(history))
            for i in range(n):
                w.writerows(self._rows(i, {k: v[i] for k, v in history.items()}))
        self.fields = list(history) if n else None

    def append(self, it: int, row: dict):
        new = self.fields is None
        if not new:  # the file's column order (a restored history's may differ from a fresh row's)
            if set(row) != set(self.fields):
                raise ValueError(f"metrics {sorted(row)} do not fit {self.path}'s columns {sorted(self.fields)}")
            row = {k: row[k] for k in self.fields}
        with open(self.path, "w" if new else "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(self.header(row))
                self.fields = list(row)
            w.writerows(self._rows(it, row))



METRICS_ARCHIVE = "curves.jsonl"  # a study's metrics.csv files, one line each, kept where the run folders are not


def archive_metrics(study: str, pattern: str = "*") -> int:
    """Gather the metrics.csv files under the study folder ``study`` whose path relative to it matches the glob
    ``pattern`` (outside checkpoints) into ``study/curves.jsonl``:
    one line per file, its path relative to the study, its header and its rows as written (text, so a reader gets
    exactly what the file held). Entries whose file is gone are kept; a file present replaces its entry. Returns the
    number of entries. The run folders stay out of git; their learning curves travel in this one file."""
    import fnmatch

    entries = _archived(study)
    for root, dirs, files in os.walk(study):
        dirs[:] = sorted(d for d in dirs if d != "checkpoints")
        if "metrics.csv" in files and fnmatch.fnmatch(os.path.relpath(os.path.join(root, "metrics.csv"), study),
                                                      pattern):
            path = os.path.join(root, "metrics.csv")
            with open(path, newline="") as f:
                table = list(csv.reader(f))
            if table:
                entries[os.path.relpath(path, study)] = dict(header=table[0], rows=table[1:])
    write_text(os.path.join(study, METRICS_ARCHIVE),
               "".join(json.dumps(dict(path=rel, **entries[rel])) + "\n" for rel in sorted(entries)))
    return len(entries)


def _archived(study: str) -> dict:
    path = os.path.join(study, METRICS_ARCHIVE)
    if not os.path.exists(path):
        return {}
    out = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                e = json.loads(line)
                out[e.pop("path")] = e
    return out


def read_metrics(study: str, rel: str) -> list[dict] | None:
    """The rows of the metrics.csv ``study/rel`` as ``csv.DictReader`` gives them: from the file, or where it is gone
    from the study's :data:`METRICS_ARCHIVE`; None when neither holds it."""
    path = os.path.join(study, rel)
    if os.path.exists(path):
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    e = _archived(study).get(os.path.normpath(rel))
    return None if e is None else [dict(zip(e["header"], r, strict=True)) for r in e["rows"]]


def metrics_paths(study: str, pattern: str) -> list[str]:
    """The metrics.csv paths (relative to ``study``) matching the glob ``pattern``, on disk or archived, sorted."""
    import fnmatch
    import glob

    on_disk = {os.path.relpath(p, study) for p in glob.glob(os.path.join(study, pattern))}
    return sorted(on_disk | {p for p in _archived(study) if fnmatch.fnmatch(p, pattern)})
