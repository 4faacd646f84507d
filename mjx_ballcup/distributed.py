"""One program over several processes (and machines): ``jax.distributed`` with CPU collectives (gloo).

Each process holds its own XLA devices; :func:`initialize` joins them into one set of global devices, so the
compiled iteration's ``shard_map`` over all devices (the seeds of a sweep, or the batch of rollouts of one seed)
splits over the processes exactly as it splits over the host devices of one process: each device runs the same
program on its shard, and the numbers equal those of one process with as many devices
(``tests/test_distributed.py``). Every process runs the same command; process 0 writes the run folder, process
``k`` > 0 writes the same files into ``out/process_k`` (:func:`run_folder`) except the checkpoints, which process
0 alone writes and, on a resume, reads and sends to the others (:func:`broadcast_from_0`): nothing depends on a
shared file system.

On two machines (``host0`` reachable on port 12355 from both)::

    mjx-ballcup learn --out runs/x --coordinator host0:12355 --num-processes 2 --process-id 0   # on host0
    mjx-ballcup learn --out runs/x --coordinator host0:12355 --num-processes 2 --process-id 1   # on host1
"""

from __future__ import annotations

import os

import numpy as np


class DistributedError(RuntimeError):
    """Bad multi-process settings (coordinator, process count or id), or jax initialised too early."""


def initialize(coordinator: str, num_processes: int, process_id: int, *, timeout_s: int = 300) -> None:
    """Join this process to ``num_processes`` processes coordinated at ``coordinator`` ("host:port").

    Must run before jax initialises its backend (before the first computation); with ``num_processes`` 1 it
    does nothing. The CPU collectives are gloo's.
    """
    if not isinstance(num_processes, int) or num_processes < 1:
        raise DistributedError(f"--num-processes must be a whole number >= 1, got {num_processes!r}")
    if not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise DistributedError(f"--process-id must be in 0 .. {num_processes - 1}, got {process_id!r}")
    if num_processes == 1:
        return
    host, sep, port = (coordinator or "").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"--coordinator must be host:port (e.g. localhost:12355), got {coordinator!r}")
    from mjx_ballcup import _xla

    if _xla.backend_initialised():
        raise DistributedError("jax is already initialised: join the processes (mjx_ballcup.distributed."
                               "initialize) before the first jax computation")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    import sys

    print(f"process {process_id} of {num_processes}: joining at {coordinator}, waiting up to {timeout_s} s for the "
          f"other {num_processes - 1}", file=sys.stderr, flush=True)
    try:
        # process 0 serves the coordination on the address given, not on every interface (jax's default: [::]:port)
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=timeout_s, coordinator_bind_address=coordinator)
    except Exception as exc:  # noqa: BLE001 - jax's (gRPC's) errors are long: one line, naming what was awaited
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
        raise DistributedError(f"process {process_id} of {num_processes} could not join at {coordinator} within "
                               f"{timeout_s} s (are all {num_processes} processes started, with the same "
                               f"--coordinator?): {first}") from None


def check_same(obj, what: str) -> None:
    """Over several processes: every process's ``obj`` (JSON-able: its config and options) must be process 0's;
    where one differs, every process raises a :class:`DistributedError` naming the processes and the keys."""
    if process_count() == 1:
        return
    import json

    from jax.experimental import multihost_utils

    mine = json.dumps(obj, sort_keys=True)
    theirs = broadcast_from_0(mine)
    same = np.asarray(multihost_utils.process_allgather(np.array([int(mine == theirs)], np.int32))).reshape(-1)
    if not same.all():
        a, b = json.loads(mine), json.loads(theirs)
        keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)) if isinstance(a, dict) else []
        bad = [int(i) for i in np.flatnonzero(same == 0)]
        raise DistributedError(f"the processes were given different {what}: process(es) {bad} differ from process 0"
                               + (f" here in {', '.join(keys)}" if keys else "") + "; every process runs the same "
                               "command")


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


BARRIER_TIMEOUT_S = 3600  # a process may still be compiling what another runs already
_barriers = [0]


def barrier() -> None:
    """Over several processes: wait until every process is here (the coordination service's barrier, before a
    collective: gloo gives a peer only 30 s to join a collective's first use, less than a compilation takes)."""
    if process_count() == 1:
        return
    from jax._src import distributed as jax_distributed

    _barriers[0] += 1  # every process passes the same barriers in the same order
    jax_distributed.global_state.client.wait_at_barrier(f"mjx_ballcup_{_barriers[0]}", BARRIER_TIMEOUT_S * 1000)


def run_folder(out: str) -> str:
    """The run folder this process writes: ``out`` for process 0, ``out/process_k`` for process k > 0."""
    k = process_index()
    return out if k == 0 else os.path.join(out, f"process_{k}")


def to_host(tree):
    """``jax.device_get`` that also reads arrays spread over the devices of several processes (every process gets
    the whole array; all processes must call it together for such arrays)."""
    import jax

    if process_count() > 1:
        barrier()

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.is_fully_replicated:
                return np.asarray(x.addressable_data(0))
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return jax.device_get(x)

    return jax.tree.map(one, tree)


def put(tree, sharding):
    """``jax.device_put`` onto a sharding that may span the devices of several processes: every process passes the
    same host values and keeps the shards of its own devices."""
    import jax

    if sharding is None or sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)
    barrier()

    def one(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        x = np.asarray(jax.device_get(x))
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(one, tree)


def replicate(tree, mesh):
    """Over several processes: ``tree`` (the same host values in every process) on every device of ``mesh``, as
    the arguments of a program that spans them all; with one process ``tree`` itself."""
    import jax

    if process_count() == 1:
        return tree
    return put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def broadcast_from_0(obj):
    """Process 0's ``obj`` in every process; all must call it together (the others pass anything). ``obj`` is
    made of dicts with string keys, lists, tuples (received as lists), strings, numbers, None and NumPy arrays (a
    restored checkpoint, an error's name and message): sent as a JSON header and the arrays' raw bytes (NumPy's
    .npz without pickle), so nothing received is ever executed."""
    if process_count() == 1:
        return obj
    from jax.experimental import multihost_utils

    barrier()
    data = _encode(obj) if process_index() == 0 else np.zeros(0, np.uint8)
    size = int(multihost_utils.broadcast_one_to_all(np.array([data.size], np.int64))[0])
    buf = np.zeros(size, np.uint8)
    buf[:data.size] = data
    return _decode(np.asarray(multihost_utils.broadcast_one_to_all(buf)).tobytes())


def _encode(obj) -> np.ndarray:
    import io
    import json

    arrays = []

    def walk(x):
        if isinstance(x, np.ndarray | np.generic):
            arrays.append(np.asarray(x))
            return {"__array__": len(arrays) - 1}
        if isinstance(x, dict):
            return {"__dict__": [[str(k), walk(v)] for k, v in x.items()]}
        if isinstance(x, list | tuple):
            return [walk(v) for v in x]
        if x is None or isinstance(x, bool | int | float | str):
            return x
        raise TypeError(f"broadcast_from_0 sends no {type(x).__name__}")

    header = json.dumps(walk(obj)).encode()
    f = io.BytesIO()
    np.savez(f, header=np.frombuffer(header, np.uint8), **{f"a{i}": a for i, a in enumerate(arrays)})
    return np.frombuffer(f.getvalue(), np.uint8)


def _decode(raw: bytes):
    import io
    import json

    with np.load(io.BytesIO(raw), allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}

    def walk(x):
        if isinstance(x, dict) and "__array__" in x:
            return arrays[f"a{x['__array__']}"]
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x["__dict__"]}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(json.loads(arrays.pop("header").tobytes().decode()))
