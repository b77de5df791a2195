"""The room agent: runs sessions on a phantom beside it for a trackqa server elsewhere.

``trackqa agent --server URL --token TOKEN --phantom NAME --port socket://... --tracker
sim:polaris-like`` polls the server for queued sessions of its phantom, claims one
(taking its lease), runs it with the same :class:`~app.hardware.runner.TrajectoryRunner`
as the server, and streams the raw data back:

* every completed pose (and the frames after the last one) becomes a *block*, written to
  the session's journal on local disk (:mod:`app.agent.journal`, fsynced) before it is
  sent, and sent until the server acknowledges it; an upload is keyed by session and
  block number, so a repeat is acknowledged without being stored twice;
* a heartbeat every ``heartbeat_s`` renews the lease; its answer carries an abort, which
  stops the phantom at once. Without an answer for longer than the lease the agent stops
  the phantom too: the server will have given the session up;
* a network break or a server restart is ridden out: the run goes on, blocks pile up in
  the journal, and are sent when the server answers again;
* at the end the agent reports the outcome with its block count; the server checks it has
  every block, then analyses the session.

At start the agent first sends whatever earlier runs left unsent in its journals.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from app.agent.journal import SessionJournal, block_body, pending_journals
from app.storage.rawcodec import pose_block_fields

log = logging.getLogger("trackqa.agent")

#: Statuses that end a request's retries: the server said no, for good.
_FATAL = (400, 401, 403, 404, 413, 422)


class AgentStoppedError(Exception):
    """The agent was asked to stop (SIGTERM/Ctrl-C) while waiting on the server."""


class AgentRefusedError(Exception):
    """The server refused a request for good (a revoked token, a hostile-input check)."""

    def __init__(self, status: int, body: dict[str, Any]) -> None:
        super().__init__(f"{status} {body.get('code')}: {body.get('detail')}")
        self.status = status
        self.body = body


@dataclass
class AgentConfig:
    server_url: str
    token: str
    phantom: str
    port_url: str
    tracker: str
    state_dir: Path
    #: virtual seconds per wall second for a ``sim:`` tracker (demos and tests)
    speed: float = 1.0
    #: the simulated tracker's seed; default: the one the server gives (the session id)
    seed: int | None = None
    poll_s: float = 1.0
    request_timeout_s: float = 5.0
    #: how long to wait between retries while the server does not answer
    retry_s: tuple[float, float] = (0.1, 1.0)


@dataclass
class RunStats:
    """Figures of one session's run, written to the journal as ``summary.json``."""

    session_id: int
    status: str = ""
    n_blocks: int = 0
    n_frames: int = 0
    bytes_journalled: int = 0
    max_unacked_blocks: int = 0
    max_unacked_bytes: int = 0
    failed_requests: int = 0
    #: the longest time the server did not answer, and how long after it answered again
    #: every block journalled meanwhile was acknowledged
    longest_outage_s: float = 0.0
    catch_up_s: float = 0.0
    abort_seen_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class Api:
    """The agent's HTTP calls, with retries on a broken network or a restarting server."""

    def __init__(self, cfg: AgentConfig, stop: threading.Event) -> None:
        self.cfg = cfg
        self.stop = stop
        self.client = httpx.Client(
            base_url=cfg.server_url.rstrip("/") + "/api/v1/agent",
            headers={"Authorization": f"Bearer {cfg.token}"},
            timeout=cfg.request_timeout_s,
        )
        self.failed = 0
        self._lock = threading.Lock()
        self._down_since: float | None = None
        self.longest_outage_s = 0.0
        self.last_recovery_at: float | None = None

    def close(self) -> None:
        self.client.close()

    def _note(self, ok: bool) -> None:
        now = time.monotonic()
        with self._lock:
            if ok and self._down_since is not None:
                self.longest_outage_s = max(self.longest_outage_s, now - self._down_since)
                self._down_since = None
                self.last_recovery_at = now
            elif not ok:
                self.failed += 1
                if self._down_since is None:
                    self._down_since = now

    def once(self, method: str, path: str, body: dict[str, Any]) -> httpx.Response | None:
        """One attempt: the response, or None if the server could not be reached."""
        try:
            r = self.client.request(method, path, json=body)
        except httpx.TransportError as exc:
            log.debug("%s %s: %s", method, path, exc)
            self._note(False)
            return None
        if r.status_code >= 500:
            self._note(False)
            return None
        self._note(True)
        return r

    def call(
        self, method: str, path: str, body: dict[str, Any], deadline_s: float | None = None
    ) -> httpx.Response:
        """Retry until the server answers (below 500); raise AgentStoppedError on stop."""
        lo, hi = self.cfg.retry_s
        wait = lo
        t_end = None if deadline_s is None else time.monotonic() + deadline_s
        while True:
            r = self.once(method, path, body)
            if r is not None:
                return r
            if t_end is not None and time.monotonic() >= t_end:
                raise TimeoutError(f"{method} {path}: no answer from the server")
            if self.stop.wait(wait):
                raise AgentStoppedError
            wait = min(hi, wait * 2)


def _json(r: httpx.Response) -> dict[str, Any]:
    try:
        out = r.json()
    except ValueError:
        return {"detail": r.text[:200], "code": "error"}
    return out if isinstance(out, dict) else {"detail": str(out)[:200], "code": "error"}


class SessionRun:
    """One claimed session: the runner in this thread, uploader and heartbeat threads."""

    def __init__(
        self,
        agent: RoomAgent,
        journal: SessionJournal,
        claim: dict[str, Any],
        *,
        live: bool = True,
    ) -> None:
        self.live = live  # False: a journal left by an earlier run, sent without heartbeats
        self.agent = agent
        self.api = agent.api
        self.journal = journal
        self.claim = claim
        self.sid = int(claim["session_id"])
        #: the id the lease was taken under (an earlier run's, for a journal it left)
        self.agent_id = str(claim.get("agent_id") or agent.agent_id)
        self.stats = RunStats(self.sid)
        self.bodies: list[dict[str, Any]] = journal.blocks()
        self.acked: set[int] = journal.acked()
        self._sizes: dict[int, int] = {}
        self._cond = threading.Condition()
        self._recorded_all = False
        self._ended = threading.Event()  # the completion was acknowledged (or given up)
        self._lost_lease = False
        self._reported = False
        self.runner: Any = None
        self._stop_reason: str | None = None
        self._n_saved = 0

    # -- the journal and the uploader --------------------------------------------------
    def record(self, body: dict[str, Any]) -> None:
        """Journal a block (durable on return), then queue it for upload."""
        size = self.journal.append(body)
        with self._cond:
            self.bodies.append(body)
            self._sizes[body["seq"]] = size
            self.stats.bytes_journalled += size
            unacked = [i for i in range(len(self.bodies)) if i not in self.acked]
            self.stats.max_unacked_blocks = max(self.stats.max_unacked_blocks, len(unacked))
            self.stats.max_unacked_bytes = max(
                self.stats.max_unacked_bytes, sum(self._sizes.get(i, 0) for i in unacked)
            )
            self._cond.notify_all()

    def _next_unacked(self) -> int | None:
        for i in range(len(self.bodies)):
            if i not in self.acked:
                return i
        return None

    def upload_all(self) -> None:
        """Send every journalled block in order until each is acknowledged."""
        aid = self.agent_id
        while True:
            with self._cond:
                i = self._next_unacked()
                while i is None and not self._recorded_all:
                    self._cond.wait(0.5)
                    i = self._next_unacked()
                if i is None:
                    return
                body = self.bodies[i]
            r = self.api.call("PUT", f"/sessions/{self.sid}/blocks/{i}", {**body, "agent_id": aid})
            if r.status_code in (200, 201):
                self.journal.ack(i)
                with self._cond:
                    self.acked.add(i)
                continue
            out = _json(r)
            if r.status_code == 409 and out.get("code") == "out_of_order":
                expected = int(out.get("expected_seq", 0))
                with self._cond:  # the server has fewer blocks than we thought: resend
                    self.acked = {k for k in self.acked if k < expected}
                continue
            if r.status_code == 409 and out.get("code") == "lease_lost":
                self._lose_lease(out)
                return
            raise AgentRefusedError(r.status_code, out)

    # -- heartbeats --------------------------------------------------------------------
    def heartbeat_loop(self) -> None:
        period = float(self.claim.get("heartbeat_s", 0.25))
        ttl = float(self.claim.get("lease_ttl_s", 30.0))
        last_ok = time.monotonic()
        path = f"/sessions/{self.sid}/heartbeat"
        next_at = time.monotonic()
        while not self._ended.is_set():
            next_at += period  # a fixed rate: a slow answer does not stretch the interval
            r = self.api.once("POST", path, {"agent_id": self.agent_id})
            now = time.monotonic()
            if r is not None and r.status_code == 200:
                last_ok = now
                abort = _json(r).get("abort")
                if abort and self._stop_reason is None:
                    self.stats.abort_seen_s = time.time()
                    self.stop(str(abort))
            elif r is not None and r.status_code == 409:
                if self._reported:  # the server has taken the session over: done
                    return
                self._lose_lease(_json(r))
            elif r is not None and r.status_code in _FATAL:
                log.error("heartbeat refused: %s", _json(r))
                self.stop("the server refused the agent's heartbeat")
            elif now - last_ok > ttl:
                # The server has given the session up by now: the phantom must not move on.
                self.stop(f"no answer from the server for {now - last_ok:.0f} s")
            next_at = max(next_at, time.monotonic())
            self._ended.wait(next_at - time.monotonic())

    def _lose_lease(self, out: dict[str, Any]) -> None:
        if not self._lost_lease:
            log.error("session %s: lease lost (%s); stopping the phantom", self.sid, out)
        self._lost_lease = True
        self.stop("the agent lost the session's lease")

    def stop(self, reason: str) -> None:
        if self._stop_reason is None:
            self._stop_reason = reason
        runner = self.runner
        if runner is not None:
            runner.stop(reason)

    # -- the run -----------------------------------------------------------------------
    def on_pose(self, rec: Any) -> None:
        self.record(block_body(len(self.bodies), rec.frames, **pose_block_fields(rec)))
        self._n_saved += len(rec.frames)

    def run(self) -> RunStats:
        hb = threading.Thread(target=self.heartbeat_loop, name=f"agent-hb-{self.sid}", daemon=True)
        up_error: list[BaseException] = []

        def upload() -> None:
            try:
                self.upload_all()
            except BaseException as exc:  # reported after the run
                up_error.append(exc)
                self.stop(f"uploads refused: {exc}")

        up = threading.Thread(target=upload, name=f"agent-up-{self.sid}", daemon=True)
        if self.live:
            hb.start()
        up.start()
        try:
            if self.journal.ended() is None:
                status, reason = self._acquire()
                self.journal.end(status, reason, len(self.bodies))
            with self._cond:
                self._recorded_all = True
                self._cond.notify_all()
            up.join()
            t_flushed = time.monotonic()
            if up_error and not isinstance(up_error[0], AgentStoppedError):
                log.error("session %s: %s", self.sid, up_error[0])
            if up_error or self._lost_lease:
                self.stats.status = "lease lost" if self._lost_lease else "refused"
                return self.stats
            self._complete()
            rec = self.api.last_recovery_at
            if rec is not None:
                self.stats.catch_up_s = max(0.0, t_flushed - rec)
            return self.stats
        finally:
            self._ended.set()
            if self.live:
                hb.join(5)
            self.stats.n_blocks = len(self.bodies)
            self.stats.n_frames = sum(int(b["n_frames"]) for b in self.bodies)
            self.stats.failed_requests = self.api.failed
            self.stats.longest_outage_s = self.api.longest_outage_s
            with contextlib.suppress(OSError):
                import json

                (self.journal.dir / "summary.json").write_text(json.dumps(self.stats.__dict__))

    def _complete(self) -> None:
        end = self.journal.ended() or {}
        body = {
            "agent_id": self.agent_id,
            "status": end.get("status", "failed"),
            "reason": end.get("reason"),
            "n_blocks": int(end.get("n_blocks", len(self.bodies))),
        }
        r = self.api.call("POST", f"/sessions/{self.sid}/complete", body)
        out = _json(r)
        if r.status_code == 200:
            self._reported = True
            self.journal.mark_done()
            self.stats.status = str(out.get("status", body["status"]))
            log.info("session %s: reported %s", self.sid, body["status"])
            return
        if r.status_code == 409 and out.get("code") == "lease_lost":
            self.stats.status = "lease lost"
            return
        raise AgentRefusedError(r.status_code, out)

    def _acquire(self) -> tuple[str, str | None]:
        from app.core.clock import Clock, RealClock, ScaledClock
        from app.core.kinematics import PhantomGeometry
        from app.core.protocols import Protocol
        from app.hardware.phantom import PhantomError, open_phantom
        from app.hardware.runner import TrajectoryRunner
        from app.hardware.trackers import TrackerError, is_simulated_tracker, open_tracker
        from app.hardware.trackers.ndi import emulated_hardware

        cfg = self.agent.cfg
        protocol = Protocol.from_dict(self.claim["protocol"])
        geometry = (
            PhantomGeometry.from_dict(self.claim["geometry"])
            if self.claim.get("geometry")
            else None
        )
        clock: Clock = RealClock()
        emulated = cfg.tracker.startswith("ndi:")  # trackqa ndi-sim, once it says so
        if cfg.speed != 1.0 and (is_simulated_tracker(cfg.tracker) or emulated):
            clock = ScaledClock(cfg.speed)
        seed = cfg.seed if cfg.seed is not None else int(self.claim.get("seed", self.sid))
        phantom = tracker = None
        try:
            try:
                phantom = open_phantom(cfg.port_url, geometry, clock=clock)
                tracker = open_tracker(cfg.tracker, phantom=phantom, clock=clock, seed=seed)
                if emulated and cfg.speed != 1.0 and not emulated_hardware(phantom, tracker):
                    return "failed", (
                        f"the agent runs --speed {cfg.speed:g} only against trackqa's "
                        "simulators, and this phantom or tracker is real hardware: run it "
                        "without --speed"
                    )
            except (PhantomError, TrackerError, ValueError, OSError) as exc:
                return "failed", f"the agent cannot open the hardware: {exc}"
            runner = TrajectoryRunner(phantom, tracker, protocol, clock=clock, on_pose=self.on_pose)
            self.runner = runner
            if self._stop_reason is not None:
                runner.stop(self._stop_reason)
            result = runner.run()
        finally:
            if tracker is not None:
                with contextlib.suppress(Exception):
                    tracker.close()
            if phantom is not None:
                with contextlib.suppress(Exception):
                    phantom.close()
        tail = _frames_from(result.frames, self._n_saved)
        if len(tail):
            self.record(block_body(len(self.bodies), tail))
        log.info("session %s: run %s %s", self.sid, result.status, result.reason or "")
        return result.status, result.reason or None


def _frames_from(frames: Any, start: int) -> Any:
    """``frames[start:]`` as a FrameSet (every column, provenance included)."""
    from dataclasses import fields, replace

    cut = {
        f.name: getattr(frames, f.name)[start:]
        for f in fields(frames)
        if getattr(frames, f.name) is not None
    }
    return replace(frames, **cut)


class RoomAgent:
    """The agent's main loop (see the module docstring); ``stop()`` from any thread."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.agent_id = uuid.uuid4().hex[:16]
        #: set by the first stop(): claim nothing more, stop the phantom, send what is left
        self.stop_event = threading.Event()
        #: set by a second stop(): give up waiting for the server too
        self.hard_stop = threading.Event()
        self.api = Api(cfg, self.hard_stop)
        self.current: SessionRun | None = None
        self.finished: list[RunStats] = []
        Path(cfg.state_dir).mkdir(parents=True, exist_ok=True)

    def stop(self) -> None:
        """Stop the phantom (a run in hand ends ``aborted``, its data sent) and exit; a
        second call also stops waiting for the server (the journal keeps what is unsent)."""
        if self.stop_event.is_set():
            self.hard_stop.set()
        self.stop_event.set()
        run = self.current
        if run is not None:
            run.stop("the room agent was stopped")

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    def run_forever(self, max_sessions: int | None = None) -> None:
        try:
            self.resume()
            while not self.stop_event.is_set():
                if max_sessions is not None and len(self.finished) >= max_sessions:
                    return
                claim = self.claim_once()
                if claim is None:
                    self.stop_event.wait(self.cfg.poll_s)
                    continue
                self.run_session(claim)
        except AgentStoppedError:
            pass
        finally:
            self.api.close()

    def claim_once(self) -> dict[str, Any] | None:
        r = self.api.once(
            "POST", "/claim", {"agent_id": self.agent_id, "phantom": self.cfg.phantom}
        )
        if r is None or r.status_code == 204:
            return None
        out = _json(r)
        if r.status_code != 200:
            raise AgentRefusedError(r.status_code, out)
        return out

    def run_session(self, claim: dict[str, Any]) -> RunStats:
        journal = SessionJournal(self.cfg.state_dir, int(claim["session_id"]))
        journal.write_claim({**claim, "agent_id": self.agent_id})
        run = SessionRun(self, journal, claim)
        self.current = run
        if self.stop_event.is_set():
            run.stop("the room agent was stopped")
        try:
            stats = run.run()
        finally:
            self.current = None
        self.finished.append(stats)
        log.info("session %s: %s", stats.session_id, stats.__dict__)
        return stats

    def resume(self) -> None:
        """Send what earlier runs of the agent left in their journals.

        A run that ended is reported as it ended; one cut off mid-run (the agent died) is
        sent as far as it got (the server has marked it ``interrupted`` by then).
        """
        for journal in pending_journals(self.cfg.state_dir):
            claim = journal.claim()
            if claim is None:
                continue
            if journal.ended() is None:
                journal.end("interrupted", "the room agent stopped mid-run", len(journal.blocks()))
            run = SessionRun(self, journal, claim, live=False)
            try:
                stats = run.run()
                log.info("session %s: journal sent (%s)", journal.session_id, stats.__dict__)
            except AgentRefusedError as exc:
                log.error("session %s: journal refused: %s", journal.session_id, exc)
            if not journal.done:
                journal.mark_done()  # sent as far as the server takes it; the file stays
