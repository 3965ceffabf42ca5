"""Runs on several processes and hosts: JAX's distributed runtime, and a local launcher.

Every process of a job runs the same command.  The harness gives chunk ``i`` of each
run to process ``i % N`` (:class:`mcrender.stats.harness.Session`); a process
publishes the float64 statistics of each chunk it computed, process 0 merges all the
chunks in grid order and publishes the merged statistics, which every process then
returns: all of them hold the same bits, and the same bits as one process would.

Transport: the key-value store of JAX's coordination service
(``jax._src.distributed.global_state.client``), not XLA collectives.  The chunks of a
run are ragged in time (paths of random length), their statistics are float64
host arrays merged in a fixed order, and the processes may have different device
counts: an all-gather of device arrays would need a lock-step schedule and a
CPU collectives backend (gloo) on every host, while a key-value put/get needs
neither, and the coordination service's heartbeats already detect a dead process
(``heartbeat_timeout_seconds``: JAX then ends every process with an error).  Its
cost is a star: every value passes through the coordinator (benchmarks/README.md,
"Scaling model").

:func:`launch` is ``--processes N`` on one machine: it starts N workers on
loopback, shows process 0's output, and ends the job as soon as a worker fails.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from mcrender.io.checkpoint import CheckpointError, from_bytes, to_bytes

__all__ = ["Exchange", "initialize", "launch", "shared_store", "HEARTBEAT_SECONDS"]

#: A process silent this long is dead: JAX's coordination service ends the job.
HEARTBEAT_SECONDS = 10
#: Exit statuses that are the job's answer, not a failure: bad input, a time limit.
_JOB_STATUS = (2, 3)
#: Polling intervals of :meth:`Exchange.first` (seconds): short, then longer.
_POLL = (0.002, 0.05)


class Exchange:
    """The processes of a job, seen from one of them (the harness's ``exchange``)."""

    def __init__(self, client, index: int, count: int, namespace: str = "mcrender"):
        self.client, self.index, self.count = client, int(index), int(count)
        self.namespace = namespace

    def put(self, key: str, arrays: dict) -> None:
        self.client.key_value_set_bytes(f"{self.namespace}/{key}", to_bytes(arrays))

    def get(self, key: str) -> dict | None:
        """The arrays of ``key``, None while it is not set."""
        try:
            blob = self.client.key_value_try_get_bytes(f"{self.namespace}/{key}")
        except Exception as err:  # JaxRuntimeError NOT_FOUND: not yet there
            if "NOT_FOUND" not in str(err):
                raise
            return None
        return from_bytes(blob)[0]

    def first(self, keys: list[str]) -> tuple[str, dict]:
        """Wait for the first of ``keys`` to be set; return it and its arrays."""
        delay = _POLL[0]
        while True:
            for key in keys:
                data = self.get(key)
                if data is not None:
                    return key, data
            time.sleep(delay)
            delay = min(delay * 2, _POLL[1])


def initialize(coordinator: str | None, num_processes: int | None,
               process_id: int | None) -> Exchange:  # fmt: skip
    """Join the job (``jax.distributed.initialize``; all None: JAX's cluster
    auto-detection) and return this process's :class:`Exchange`."""
    import jax
    from jax._src import distributed

    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        heartbeat_timeout_seconds=HEARTBEAT_SECONDS,
        initialization_timeout=60,
        shutdown_timeout_seconds=60,
    )
    return Exchange(distributed.global_state.client, jax.process_index(),
                    jax.process_count())  # fmt: skip


def shared_store(exchange: Exchange | None, store):
    """The checkpoint every process resumes from: process 0 reads the file and
    publishes what it read (or its error); the others store nothing."""
    if exchange is None or store is None:
        return store
    if exchange.index == 0:
        try:
            state = store.load()
        except CheckpointError as err:
            exchange.put("checkpoint", {"error": np.frombuffer(str(err).encode(),
                                                               np.uint8)})  # fmt: skip
            raise
        blob = b"" if state is None else to_bytes(state[1], state[0])
        exchange.put("checkpoint", {"blob": np.frombuffer(blob, np.uint8)})
        return _Loaded(state, store)
    _, data = exchange.first(["checkpoint"])
    if "error" in data:
        raise CheckpointError(bytes(data["error"]).decode())
    blob = bytes(data["blob"])
    if not blob:
        return _Loaded(None)
    arrays, meta = from_bytes(blob)
    return _Loaded((meta, arrays))


class _Loaded:
    """A store whose state was read once (process 0 still saves to the file)."""

    def __init__(self, state, store=None):
        self.state, self.store = state, store

    def load(self):
        return self.state

    def save(self, meta, arrays) -> None:  # only process 0 saves (Session checks)
        if self.store is not None:
            self.store.save(meta, arrays)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(argv: list[str], processes: int, poll: float = 0.05) -> int:
    """Run ``mcrender ARGV`` as ``processes`` workers on this machine (loopback).

    Worker 0 shows its output; the others' output is dropped unless one fails (its
    error is shown).  When a worker fails, the others are killed at once and the
    job fails (exit 1), nothing written: only worker 0 writes, and only at the end,
    atomically.  Returns worker 0's exit status when every worker succeeds.
    """
    port = _free_port()
    workers, errors = [], []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for i in range(processes):
        cmd = [sys.executable, "-m", "mcrender.cli", *argv,
               "--coordinator", f"127.0.0.1:{port}", "--num-processes",
               str(processes), "--process-id", str(i)]  # fmt: skip
        out = None if i == 0 else subprocess.DEVNULL
        # a file, not a pipe: a worker that writes more than a pipe holds while
        # nobody reads it would block, and the job would hang
        err = None if i == 0 else tempfile.TemporaryFile()
        errors.append(err)
        workers.append(subprocess.Popen(cmd, stdout=out, stderr=err, env=env,
                                        start_new_session=True,
                                        preexec_fn=_die_with_parent))  # fmt: skip
    try:
        while True:
            codes = [w.poll() for w in workers]
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed and codes[failed[0]] in _JOB_STATUS and codes[0] is None:
                # bad input or a time limit: worker 0 reports it, give it time to
                try:
                    workers[0].wait(timeout=30)
                except subprocess.TimeoutExpired:
                    pass
                codes[0] = workers[0].poll()
                failed = [0] if codes[0] not in (None, 0) else failed
            if failed:
                i = failed[0]
                _kill(workers)
                why = _describe(codes[i])
                tail = ""
                if i and errors[i] is not None:
                    errors[i].seek(0)
                    text = errors[i].read().decode(errors="replace").strip()
                    tail = text.splitlines()[-1] if text else ""
                # worker 0's own errors (bad input, a time limit) keep their status
                if i == 0 and codes[0] in _JOB_STATUS:
                    return codes[0]
                print(f"mcrender: error: worker {i} of {processes} {why}"
                      + (f" ({tail})" if tail else "")
                      + "; the job failed and nothing was written",
                      file=sys.stderr)  # fmt: skip
                return 1
            if all(c == 0 for c in codes):
                return 0
            time.sleep(poll)
    except KeyboardInterrupt:
        _kill(workers)
        raise
    finally:
        for f in errors:
            if f is not None:
                f.close()


def _die_with_parent() -> None:
    """In a worker, before it runs: on Linux, ask for SIGKILL when the launcher
    dies (even by SIGKILL), so that no worker outlives its job and waits forever."""
    if sys.platform != "linux":
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _describe(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with status {code}"


def _kill(workers) -> None:
    """SIGKILL the workers still running (each leads its own process group)."""
    for w in workers:
        if w.poll() is None:
            try:
                os.killpg(w.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                w.kill()
    for w in workers:
        try:
            w.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
