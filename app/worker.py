"""Off-websocket work for one browser tab: a worker thread where a newer request supersedes older ones.

viser calls GUI callbacks on its thread pool (or the event loop); model work there would stall the
websocket and let requests pile up. Each `Session` owns one `LatestWorker`. Work is submitted to a
*lane* ("plan", "teleop", "rollout", ...): a lane holds at most one pending job, so a new request
replaces a pending one of the same lane before it starts (the older one is dropped, never run), and a
running job can ask `is_current(ticket)` before it sends results, so stale results are not drawn over
newer ones. Lanes are served oldest-request first, one job at a time (the model is shared by all tabs).
"""

from __future__ import annotations

import contextlib
import threading
import traceback
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, ContextManager


@dataclass(frozen=True)
class Ticket:
    """Identifies one submitted job: its lane and the lane's generation number at submission."""

    lane: str
    generation: int


class LatestWorker:
    """One daemon thread; `submit(lane, fn)` where `fn(ticket)` runs on that thread. `around()`, if
    given, is a context entered on that thread around all of its jobs (e.g. `navwm.inference.kept_casts`)."""

    def __init__(self, name: str, on_error: Callable[[str, BaseException, str], None] | None = None,
                 around: Callable[[], ContextManager] | None = None):  # fmt: skip
        self._cond = threading.Condition()
        self._pending: OrderedDict[str, tuple[Ticket, Callable[[Ticket], None]]] = OrderedDict()
        self._generation: dict[str, int] = {}
        self._running: Ticket | None = None
        self._closed = False
        self._on_error = on_error
        self._around = around
        self.dropped = 0  # jobs superseded before they started (for tests and the status line)
        self._thread = threading.Thread(target=self._loop, name=f"navwm-worker-{name}", daemon=True)
        self._thread.start()

    def submit(self, lane: str, fn: Callable[[Ticket], None]) -> Ticket:
        """Queue `fn` on `lane`, replacing a job of that lane that has not started yet."""
        with self._cond:
            if self._closed:
                raise RuntimeError("LatestWorker.submit: the worker is closed")
            gen = self._generation.get(lane, 0) + 1
            self._generation[lane] = gen
            ticket = Ticket(lane, gen)
            if lane in self._pending:
                self.dropped += 1
                del self._pending[lane]  # re-insert at the end: the newest request waits its turn
            self._pending[lane] = (ticket, fn)
            self._cond.notify_all()
            return ticket

    def is_current(self, ticket: Ticket) -> bool:
        """False once a newer job was submitted to the ticket's lane (or the worker closed)."""
        with self._cond:
            return not self._closed and self._generation.get(ticket.lane, 0) == ticket.generation

    def cancel(self, lane: str) -> None:
        """Supersede whatever is pending or running on `lane` without queueing anything."""
        with self._cond:
            self._generation[lane] = self._generation.get(lane, 0) + 1
            if self._pending.pop(lane, None) is not None:
                self.dropped += 1
            self._cond.notify_all()

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until nothing is pending or running; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and self._running is None, timeout=timeout)

    @property
    def busy(self) -> bool:
        with self._cond:
            return bool(self._pending) or self._running is not None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._pending.clear()
            self._cond.notify_all()

    def _loop(self) -> None:
        with self._around() if self._around is not None else contextlib.nullcontext():
            self._serve()

    def _serve(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._closed)
                if self._closed:
                    return
                _, (ticket, fn) = self._pending.popitem(last=False)
                self._running = ticket
            try:
                fn(ticket)
            except BaseException as e:  # a failing job must never kill the tab's worker
                if self._on_error is not None:
                    try:
                        self._on_error(ticket.lane, e, traceback.format_exc())
                    except Exception:
                        traceback.print_exc()
                else:
                    traceback.print_exc()
            finally:
                with self._cond:
                    self._running = None
                    self._cond.notify_all()
