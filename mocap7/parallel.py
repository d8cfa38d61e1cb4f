"""Frame-independent work spread over the CPU's cores with forked processes.

A long take's IK is the same computation on independent blocks of frames.
`run_blocks` hands the blocks to `workers` processes forked from this one
(they see its arrays copy-on-write, nothing is pickled but the small return
values) and they write their results straight into arrays made with
`shared_empty` (anonymous shared memory: no copies back). With one worker, or
where forking is unsafe (not the main thread, a daemonic process, no fork on
the platform), everything runs here, in order.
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
    """A block failed in a worker process (the message carries its traceback)."""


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
    for w in range(1, workers):
        r, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:                               # the child: its share, then the results on the pipe
            os.close(r)
            code = 0
            try:
                payload = pickle.dumps(("ok", [(i, child_run(i)) for i in shares[w]]))
            except BaseException:                  # noqa: BLE001 - reported to the parent
                payload = pickle.dumps(("error", traceback.format_exc()))
                code = 1
            with os.fdopen(wfd, "wb") as f:
                f.write(payload)
            os._exit(code)
        os.close(wfd)
        children.append((pid, r))
    results: dict = {}
    error = None
    try:
        for n, i in enumerate(shares[0]):
            results[i] = fn(blocks[i])
            if progress is not None:
                progress(min(1.0, (n + 1) * workers / len(blocks)))
    except BaseException as e:                     # noqa: BLE001 - children are reaped first
        error = e
    for pid, r in children:
        with os.fdopen(r, "rb") as f:
            data = f.read()
        os.waitpid(pid, 0)
        if error is None:
            status, val = pickle.loads(data) if data else ("error", "a worker process died")
            if status != "ok":
                error = WorkerError(val.strip().splitlines()[-1] if val.strip() else "worker failed")
            else:
                results.update(dict(val))
    if error is not None:
        raise error
    return [results[i] for i in range(len(blocks))]
