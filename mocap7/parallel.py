"""Frame-independent work spread over the CPU's cores with forked processes.

A long take's IK is the same computation on independent blocks of frames.
`run_blocks` hands the blocks to `workers` processes forked from this one
(they see its arrays copy-on-write, nothing is pickled but the small return
values) and they write their results straight into arrays made with
`shared_empty` (anonymous shared memory: no copies back). With one worker, or
where forking is unsafe (not the main thread, a daemonic process, no fork on
the platform), everything runs here, in order; a fork that fails (no process
to spare) leaves its share to this process.
"""
from __future__ import annotations

import mmap
import multiprocessing
import os
import pickle
import threading
import traceback

import numpy as np

MIN_FRAMES_PER_WORKER = 50_000   # below this a fork costs more than it saves


def default_workers(frames: int) -> int:
    """How many processes a take of `frames` frames is worth (1 = here only)."""
    if not can_fork():
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, frames // MIN_FRAMES_PER_WORKER))


_disabled = False


def disable() -> None:
    """Run everything in this process from now on (a batch's worker processes
    call it: the batch already keeps the cores busy)."""
    global _disabled
    _disabled = True


def can_fork() -> bool:
    return (not _disabled and hasattr(os, "fork") and threading.current_thread() is threading.main_thread()
            and not multiprocessing.current_process().daemon)


def shared_empty(shape, dtype=float) -> np.ndarray:
    """An uninitialised array in anonymous shared memory (seen by forked children)."""
    dt = np.dtype(dtype)
    n = int(np.prod(shape)) * dt.itemsize
    buf = mmap.mmap(-1, max(n, 1))
    return np.frombuffer(buf, dtype=dt, count=int(np.prod(shape))).reshape(shape)


class WorkerError(RuntimeError):
    """A worker process died (a signal, the out-of-memory killer) or failed
    with an error that does not pickle (the message is its last line).
    Errors that pickle (the domain errors) are raised as themselves."""


def run_blocks(fn, blocks: list, workers: int, progress=None) -> list:
    """fn(block) for every block, in `workers` processes; returns the results
    in block order. fn's results must pickle (keep them small: big outputs go
    into shared_empty arrays). progress(fraction) is called here as blocks
    of this process finish."""
    workers = max(1, min(int(workers), len(blocks)))
    if workers == 1 or not can_fork():
        out = []
        for i, b in enumerate(blocks):
            out.append(fn(b))
            if progress is not None:
                progress((i + 1) / len(blocks))
        return out
    # interleaved shares: block i goes to process i % workers (this one is 0)
    shares = [list(range(w, len(blocks), workers)) for w in range(workers)]
    parent = os.getpid()

    def child_run(i):
        if os.getppid() != parent:                 # the parent is gone (killed): stop at once
            os._exit(1)
        return fn(blocks[i])

    children = []
    mine = list(shares[0])
    for w in range(1, workers):
        try:
            r, wfd = os.pipe()
            pid = os.fork()
        except OSError:                            # no process to spare: its share runs here
            mine += shares[w]
            continue
        if pid == 0:                               # the child: its share, then the results on the pipe
            os.close(r)
            code = 0
            try:
                payload = pickle.dumps(("ok", [(i, child_run(i)) for i in shares[w]]))
            except BaseException as e:             # noqa: BLE001 - reported to the parent
                code = 1
                try:
                    payload = pickle.dumps(("error", e, traceback.format_exc()))
                except Exception:                  # noqa: BLE001 - an exception that does not pickle
                    payload = pickle.dumps(("error", None, traceback.format_exc()))
            with os.fdopen(wfd, "wb") as f:
                f.write(payload)
            os._exit(code)
        os.close(wfd)
        children.append((pid, r))
    results: dict = {}
    error = None
    try:
        for n, i in enumerate(mine):
            results[i] = fn(blocks[i])
            if progress is not None:
                progress((n + 1) / len(mine))      # the workers keep about the same pace
    except BaseException as e:                     # noqa: BLE001 - children are reaped first
        error = e
    for pid, r in children:
        with os.fdopen(r, "rb") as f:
            data = f.read()
        os.waitpid(pid, 0)
        if error is None:
            msg = pickle.loads(data) if data else ("error", None, "a worker process died")
            if msg[0] == "ok":
                results.update(dict(msg[1]))
            elif isinstance(msg[1], Exception):
                error = msg[1]                     # the worker's own error (a domain error stays one)
            else:
                tb = msg[2].strip()
                error = WorkerError(tb.splitlines()[-1] if tb else "a worker process failed")
    if error is not None:
        raise error
    return [results[i] for i in range(len(blocks))]
