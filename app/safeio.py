"""File reads for the explorer that can neither block nor exhaust it (issue 17).

Frames, labels, meta.json and traj_data.pkl come from folders other people wrote. A name that is a
named pipe blocks `open` until some writer appears, a stale network mount blocks any call, and a
huge file exhausts memory. So every read here

  - refuses a path that is not a regular file, or larger than `MAX_FILE_BYTES` (a stat never blocks
    on a pipe), before anything opens it;
  - runs on its own daemon thread and is given up after `timeout` seconds with a GNMFormatError
    naming the file (the thread, stuck in the kernel, is left behind; at most `MAX_STUCK` of them
    may exist, then reads are refused outright until they come back).

`TimedCache` is the LRU cache of decoded files the app shares between tabs, filled through `read`.
"""

from __future__ import annotations

import os
import stat
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from navwm.data.gnm import GNMFormatError

T = TypeVar("T")

READ_TIMEOUT_S = 5.0
MAX_FILE_BYTES = 256 * 2**20  # a frame, label map or pickle larger than this is not one
MAX_STUCK = 8

_stuck = threading.BoundedSemaphore(MAX_STUCK)  # one slot per read in flight


def check_regular(path: str | os.PathLike, max_bytes: int = MAX_FILE_BYTES) -> None:
    """Raise GNMFormatError unless `path` is a regular file of at most `max_bytes` (never blocks)."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise GNMFormatError(f"{os.fspath(path)}: missing or unreadable ({e.strerror or e})") from e
    if not stat.S_ISREG(st.st_mode):
        raise GNMFormatError(f"{os.fspath(path)}: not a regular file (a named pipe, device or folder)")
    if st.st_size > max_bytes:
        raise GNMFormatError(f"{os.fspath(path)}: {st.st_size} bytes is larger than the {max_bytes} accepted")


def timed(fn: Callable[[], T], what: str, timeout: float = READ_TIMEOUT_S) -> T:
    """`fn()` on a daemon thread, its result or its exception; GNMFormatError naming `what` when it
    takes longer than `timeout` seconds or when MAX_STUCK earlier reads are still stuck."""
    if not _stuck.acquire(timeout=0.5):
        raise GNMFormatError(f"{what}: {MAX_STUCK} earlier file reads are still stuck (a hung file system?); not reading it")
    box: dict = {}
    done = threading.Event()

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller's thread below
            box["error"] = e
        finally:
            _stuck.release()
            done.set()

    threading.Thread(target=run, name="navwm-read", daemon=True).start()
    if not done.wait(timeout):
        raise GNMFormatError(f"{what}: reading took longer than {timeout:.0f} s; given up")
    if "error" in box:
        raise box["error"]
    return box["value"]


def read_file(reader: Callable[[Path], T], path: str | os.PathLike, timeout: float = READ_TIMEOUT_S) -> T:
    """`reader(path)` for a regular, not oversized file, with the `timed` timeout."""
    check_regular(path)
    return timed(lambda: reader(Path(path)), os.fspath(path), timeout)


class TimedCache:
    """A thread-safe LRU cache of `read_file(reader, path)` results keyed by path.

    Values are shared by every tab: callers must not modify them.
    """

    def __init__(self, reader: Callable[[Path], T], maxsize: int):
        self._reader = reader
        self._maxsize = maxsize
        self._items: OrderedDict[Path, object] = OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, path: str | os.PathLike):
        key = Path(path)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = read_file(self._reader, key)
        with self._lock:
            self._items[key] = value
            while len(self._items) > self._maxsize:
                self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
