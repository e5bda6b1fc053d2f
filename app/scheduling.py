"""Sharing the one model between tabs fairly, and stopping work nobody waits for (issue 17).

    FairLock            a FIFO mutex: tabs get the model in the order they asked for it, so a tab
                        that submits job after job (a held teleop key, a playing rollout) cannot
                        keep another tab waiting; a waiter can give up its place (`abandon`)
    cancellable(check)  while a job runs inside it, every forward call of the model's modules first
                        asks `check()`; True raises `Cancelled`, which ends the job between two
                        network evaluations (e.g. between Euler steps of a long imagination)
    install_cancel_hooks(model)   the forward pre-hooks that make `cancellable` work (once per model)
    Background(fn)      fn() on a thread of its own beside the job (a plan's scene render)
    torch_threads(n)    the block's torch ops on n threads (a plan's or a teleop frame's networks on
                        both cores), then back

Why `torch_threads` switches per block rather than the app running on n threads throughout (issue
15, 2 cores): libgomp spins a worker between two parallel regions only while the process manages
no more OpenMP threads than there are CPUs; every Python thread that ever runs torch on n > 1
threads keeps a pool of its own, and beyond the CPU count every barrier sleeps and wakes through
the kernel. The app's many threads (websocket, one ui and one model worker per tab, the one that
loaded the model) then ran a plan on 2 threads no faster than on 1 (plan 417 vs 445 ms) and teleop
at half speed (10 vs 20 frames/s); the plan's networks alone ran 1.8x faster on 2 (228 vs 414 ms).
So the app runs torch on 1 thread, and only the model worker switches to n for the networks of a
plan or a teleop frame (batch 1 gains less: the bench's teleop 21 -> 25 frames/s, with the weight
casts kept, navwm.inference.kept_casts); drawing and the websocket run between them. Only onto cores
that are free: with other processes running (a training job beside the app), a barrier waits for
a thread the kernel has given to them, and a plan on 2 threads took 2270 ms instead of 725, so
`torch_threads` counts the threads running elsewhere first (`running_elsewhere`).

The hooks read a thread-local, so only the thread that runs a cancellable job can be stopped: a
forward call of another tab (or of evaluation code) never sees its check.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator


class Cancelled(Exception):
    """A job stopped because a newer request of the same tab (or its closing) superseded it."""


class FairLock:
    """Mutual exclusion granted in arrival order (threading.Lock wakes an arbitrary waiter)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._queue: deque[object] = deque()
        self._held = False

    def acquire(self, blocking: bool = True, timeout: float = -1, abandon: Callable[[], bool] | None = None,
                poll_s: float = 0.05) -> bool:  # fmt: skip
        """Wait in line; False when not blocking and busy, on timeout, or when `abandon()` turns True
        while waiting (checked every `poll_s`), in which case the place in line is given up."""
        token = object()
        deadline = None if timeout is None or timeout < 0 else time.monotonic() + timeout
        with self._cond:
            if not blocking and (self._held or self._queue):
                return False
            self._queue.append(token)
            while self._held or self._queue[0] is not token:
                now = time.monotonic()
                if (abandon is not None and abandon()) or (deadline is not None and now >= deadline):
                    self._queue.remove(token)
                    self._cond.notify_all()  # the next in line may be first now
                    return False
                wait = poll_s if abandon is not None else None
                if deadline is not None:
                    wait = min(wait if wait is not None else deadline - now, deadline - now)
                self._cond.wait(wait)
            self._queue.popleft()
            self._held = True
            return True

    def release(self) -> None:
        with self._cond:
            if not self._held:
                raise RuntimeError("FairLock.release: the lock is not held")
            self._held = False
            self._cond.notify_all()

    def locked(self) -> bool:
        with self._cond:
            return self._held

    @property
    def waiting(self) -> int:
        """Threads in line (not counting the holder)."""
        with self._cond:
            return len(self._queue)

    def __enter__(self) -> "FairLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


_local = threading.local()


@contextlib.contextmanager
def cancellable(check: Callable[[], bool]) -> Iterator[None]:
    """Run the block so that model forward calls on this thread raise Cancelled once `check()` is True."""
    outer = getattr(_local, "check", None)
    _local.check = check
    try:
        yield
    finally:
        _local.check = outer


def raise_if_cancelled() -> None:
    """Raise Cancelled when the current thread's cancellable job was superseded."""
    check = getattr(_local, "check", None)
    if check is not None and check():
        raise Cancelled("superseded by a newer request")


def _running_now() -> tuple[int, int]:
    """(threads running or runnable on the machine (/proc/loadavg), this process's threads in state R
    read just before and just after it, the larger)."""

    def mine() -> int:
        n = 0
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat") as f:
                    n += f.read().rsplit(")", 1)[1].split()[0] == "R"
            except OSError:  # the thread ended meanwhile
                pass
        return n

    before = mine()
    with open("/proc/loadavg") as f:
        running = int(f.read().split()[3].split("/")[0])
    return running, max(before, mine())


def running_elsewhere(samples: int = 3) -> int | None:
    """Threads of other processes running or runnable now (Linux /proc), None where that cannot be read.

    The fewest over `samples` back-to-back readings: this process's own threads change state between
    two reads (the websocket thread sending the plan's first message), which must not look like
    another process on a core; a job that runs beside the app (a training rank) is in every reading."""
    try:
        return min(max(0, running - mine) for running, mine in (_running_now() for _ in range(samples)))
    except (OSError, ValueError, IndexError):
        return None


_reading_lock = threading.Lock()
_last_reading: tuple[float, int | None] = (-float("inf"), None)  # (time.monotonic(), running_elsewhere())


def free_threads(n: int, max_age_s: float = 0.0) -> int:
    """`n`, less the cores other processes are running on now (at least 1). A reading of the other
    processes at most `max_age_s` old is used again: a reading costs ~2 ms of CPU with the app's ~16
    threads, a twentieth of a teleop frame."""
    global _last_reading
    if n <= 1:
        return max(n, 1)
    with _reading_lock:
        at, others = _last_reading
        if time.monotonic() - at > max_age_s:
            others = running_elsewhere()
            _last_reading = (time.monotonic(), others)
    if others is None:
        return n
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(n, cores - others))


@contextlib.contextmanager
def torch_threads(n: int | None, max_age_s: float = 0.0) -> Iterator[int]:
    """Run the block with torch on `n` threads on this thread (None: as set), then restore the count;
    fewer when other processes run on the cores (`free_threads`, from a reading at most `max_age_s`
    old). Yields the count the block runs on.

    torch's count is also the one a thread that has not run torch yet starts with: one making its
    first torch call during the block keeps `n` threads and a pool of its own (slower, as above,
    never wrong)."""
    import torch

    old = torch.get_num_threads()
    n = free_threads(n, max_age_s) if n is not None else None
    if n is None or n == old:
        yield old
        return
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(old)


class Background:
    """`fn()` on a thread of its own; `result()` waits for it and returns its value or raises its error."""

    def __init__(self, fn):
        self._out: dict = {}
        self._thread = threading.Thread(target=self._run, args=(fn,), name="navwm-background", daemon=True)
        self._thread.start()

    def _run(self, fn) -> None:
        try:
            self._out["value"] = fn()
        except BaseException as e:  # handed to the waiting job, which reports it like its own
            self._out["error"] = e

    def result(self):
        self._thread.join()
        if "error" in self._out:
            raise self._out["error"]
        return self._out["value"]


def install_cancel_hooks(model) -> int:
    """Add a forward pre-hook calling `raise_if_cancelled` to the children and grandchildren of
    `model` (a torch nn.Module: its heads, the CDiT and its blocks), which are called once or a few
    times per network evaluation, so a cancel lands within one Euler step at negligible cost;
    idempotent. Returns the number of hooked modules."""
    if getattr(model, "_navwm_cancel_hooks", None):
        return len(model._navwm_cancel_hooks)
    mods = [m for child in model.children() for m in (child, *child.children())]
    handles = [m.register_forward_pre_hook(lambda _m, _inp: raise_if_cancelled()) for m in mods]
    model._navwm_cancel_hooks = handles
    return len(handles)
