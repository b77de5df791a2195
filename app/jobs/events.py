"""Session events: an in-process broker, and a relay to the other processes.

Publishing (:meth:`EventHub.publish`) delivers an event to this process's subscribers at
once. Events that other processes' streams need (status changes, throttled progress) are
also written to the ``session_events`` table in the publisher's transaction
(:func:`app.storage.leases.record_event`); each process's worker polls that table with one
short query per tick for all of its streams and re-publishes what other processes wrote
(:class:`EventRelay`). A stream therefore holds no database connection while it waits.

A subscriber is either a thread (``get(timeout_s)``, iteration) or a coroutine on an
event loop (``await next_event(timeout_s)``); publishers are always threads.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

from app.storage import leases
from app.storage.engine import Database
from app.storage.vocab import TERMINAL_STATUSES

#: Statuses that end a session's event stream.
FINAL_STATUSES = TERMINAL_STATUSES


def is_final(event: dict[str, Any]) -> bool:
    return event.get("type") == "status" and event.get("status") in FINAL_STATUSES


def status_event(
    status: str, reason: str | None = None, result_id: int | None = None
) -> dict[str, Any]:
    return {"type": "status", "status": status, "reason": reason, "result_id": result_id}


class Subscription:
    """A stream of one session's events (dicts).

    Threads iterate it, or call ``get(timeout_s)`` (None on timeout). A coroutine awaits
    ``next_event(timeout_s)`` on the loop it subscribed from. Either way the stream ends
    after the first event with a final status. Use as a context manager, or call
    ``close()``, to unsubscribe.
    """

    def __init__(
        self, hub: EventHub, session_id: int, loop: asyncio.AbstractEventLoop | None = None
    ) -> None:
        self._hub = hub
        self.session_id = session_id
        self._loop = loop
        self._q: queue.Queue[dict[str, Any]] = queue.Queue()
        self._aq: asyncio.Queue[dict[str, Any]] | None = asyncio.Queue() if loop else None
        self.finished = False

    def put(self, event: dict[str, Any]) -> None:
        if self._aq is None:
            self._q.put(event)
            return
        assert self._loop is not None
        # A closed loop raises RuntimeError: nobody is listening any more.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._aq.put_nowait, event)

    def _seen(self, ev: dict[str, Any]) -> dict[str, Any]:
        if is_final(ev):
            self.finished = True
        return ev

    def get(self, timeout_s: float | None = None) -> dict[str, Any] | None:
        if self.finished:
            return None
        try:
            return self._seen(self._q.get(timeout=timeout_s))
        except queue.Empty:
            return None

    async def next_event(self, timeout_s: float | None = None) -> dict[str, Any] | None:
        """The next event, or None after ``timeout_s`` (asyncio subscribers only)."""
        assert self._aq is not None, "subscribe with a loop to await events"
        if self.finished:
            return None
        try:
            return self._seen(await asyncio.wait_for(self._aq.get(), timeout_s))
        except TimeoutError:
            return None

    def __iter__(self) -> Iterator[dict[str, Any]]:
        while not self.finished:
            ev = self.get(timeout_s=1.0)
            if ev is not None:
                yield ev

    def close(self) -> None:
        self._hub._remove(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EventHub:
    """In-process pub/sub of session events, with each session's last progress."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, list[Subscription]] = {}
        self._last_progress: dict[int, dict[str, Any]] = {}

    def subscribe(
        self,
        session_id: int,
        snapshot: Callable[[], list[dict[str, Any]]] | None = None,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> Subscription:
        """Subscribe; ``snapshot()`` (the current state, read from the database) runs under
        the hub's lock, so no event published meanwhile is lost or arrives before it."""
        sub = Subscription(self, session_id, loop)
        with self._lock:
            for ev in snapshot() if snapshot is not None else []:
                sub.put(ev)
            last = self._last_progress.get(session_id)
            if last is not None:
                sub.put(last)
            self._subs.setdefault(session_id, []).append(sub)
        return sub

    def publish(self, session_id: int, event: dict[str, Any]) -> None:
        event = {"session_id": session_id, **event}
        with self._lock:
            if event.get("type") == "progress":
                self._last_progress[session_id] = event
            elif event.get("status") in FINAL_STATUSES:
                self._last_progress.pop(session_id, None)
            subs = list(self._subs.get(session_id, ()))
        for sub in subs:
            sub.put(event)

    def has_subscribers(self) -> bool:
        with self._lock:
            return bool(self._subs)

    def _remove(self, sub: Subscription) -> None:
        with self._lock:
            subs = self._subs.get(sub.session_id, [])
            if sub in subs:
                subs.remove(sub)
            if not subs:
                self._subs.pop(sub.session_id, None)


class EventRelay:
    """Brings other processes' events from ``session_events`` into this process's hub.

    ``poll()`` runs one query for everything written since the last poll. Ids are taken
    in commit order only roughly (a PostgreSQL sequence hands ids out before commit), so
    each poll looks back over a window of recent ids and skips those already relayed.
    """

    #: How many ids before the newest one seen each poll looks at again.
    LOOKBACK = 256

    def __init__(self, db: Database, hub: EventHub, origin: str) -> None:
        self.db = db
        self.hub = hub
        self.origin = origin
        self._cursor = 0
        self._seen: set[int] = set()
        self._started = False

    def start(self) -> None:
        """Begin after what is in the table now: a new process relays only new events."""
        with self.db.session() as s:
            self._cursor = leases.last_event_id(s)
            recent = leases.events_since(s, max(0, self._cursor - self.LOOKBACK))
        self._seen = {row[0] for row in recent}
        self._started = True

    def poll(self) -> int:
        """Relay new events from other processes; returns how many."""
        if not self._started:
            self.start()
        after = max(0, self._cursor - self.LOOKBACK)
        with self.db.session() as s:
            rows = leases.events_since(s, after)
        n = 0
        for event_id, sid, origin, event in rows:
            self._cursor = max(self._cursor, event_id)
            if event_id in self._seen:
                continue
            self._seen.add(event_id)
            if origin != self.origin:
                self.hub.publish(sid, event)
                n += 1
        floor = self._cursor - self.LOOKBACK
        self._seen = {i for i in self._seen if i > floor}
        return n
