"""The room agent's local journal: every block it records, on disk before it is sent.

One directory per session, under the agent's state directory::

    session-<id>/
        claim.json      what the server said when the agent claimed it (written once)
        blocks.log      one JSON line per block, appended and fsynced before it is sent
        acked.log       one line per block the server acknowledged, appended and fsynced
        end.json        how the run ended (status, reason, block count), written atomically
        done            the server acknowledged the end: nothing is left to send

Nothing is ever rewritten: a block's line is the exact upload body, so a repeat after a
crash or a network break sends the same bytes, and the server's idempotent upload
acknowledges it without storing it twice. A torn line (the process died while appending)
was never sent and is skipped. A journal that is ``done`` may be deleted by the
operator; the agent never deletes one.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

from app.core.data import FrameSet
from app.storage.rawcodec import encode_frames


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a directory be synced
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_once(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def block_body(
    seq: int,
    frames: FrameSet,
    *,
    pose_id: str | None = None,
    phase: str | None = None,
    intended: Any = None,
    achieved: Any = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    dwell_end: str | None = None,
    t_move_s: float | None = None,
    t_settled_s: float | None = None,
) -> dict[str, Any]:
    """The upload body of one block (without ``agent_id``): frames as a base64 rawcodec
    blob (lossless, bit for bit), with its SHA-256."""
    blob = encode_frames(frames)
    return {
        "seq": seq,
        "pose_id": pose_id,
        "phase": phase,
        "intended": None if intended is None else [float(x) for x in intended],
        "achieved": None if achieved is None else [float(x) for x in achieved],
        "t_start_s": None if t_start_s is None else float(t_start_s),
        "t_end_s": None if t_end_s is None else float(t_end_s),
        **({"dwell_end": dwell_end} if dwell_end is not None else {}),
        **{
            k: float(v)
            for k, v in (("t_move_s", t_move_s), ("t_settled_s", t_settled_s))
            if v is not None and math.isfinite(v)
        },
        "n_frames": len(frames),
        "frames": base64.b64encode(blob).decode("ascii"),
        "sha256": hashlib.sha256(blob).hexdigest(),
    }


class SessionJournal:
    """The journal of one session (see the module docstring). Not thread-safe for two
    writers; one agent thread appends blocks, another marks them acknowledged."""

    def __init__(self, root: Path, session_id: int) -> None:
        self.session_id = session_id
        self.dir = Path(root) / f"session-{session_id}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self._blocks = self.dir / "blocks.log"
        self._acked = self.dir / "acked.log"

    # -- writing -------------------------------------------------------------------------
    def write_claim(self, claim: dict[str, Any]) -> None:
        path = self.dir / "claim.json"
        if not path.exists():
            _write_once(path, claim)

    def claim(self) -> dict[str, Any] | None:
        path = self.dir / "claim.json"
        return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None

    def append(self, body: dict[str, Any]) -> int:
        """Append one block's upload body; durable when this returns. Returns its size."""
        line = (json.dumps(body, separators=(",", ":"), allow_nan=False) + "\n").encode()
        with open(self._blocks, "ab+") as f:
            if f.tell() > 0:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":  # end a torn line left by a crash: it stays unread
                    line = b"\n" + line
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        return len(line)

    def ack(self, seq: int) -> None:
        with open(self._acked, "a", encoding="ascii") as f:
            f.write(f"{seq}\n")
            f.flush()
            os.fsync(f.fileno())

    def end(self, status: str, reason: str | None, n_blocks: int) -> None:
        _write_once(
            self.dir / "end.json", {"status": status, "reason": reason, "n_blocks": n_blocks}
        )

    def mark_done(self) -> None:
        _write_once(self.dir / "done", {"session_id": self.session_id})

    # -- reading -------------------------------------------------------------------------
    def blocks(self) -> list[dict[str, Any]]:
        """Every complete block line, in order (a torn last line is skipped)."""
        if not self._blocks.exists():
            return []
        out: list[dict[str, Any]] = []
        for raw in self._blocks.read_bytes().split(b"\n"):
            if not raw:
                continue
            try:
                body = json.loads(raw)
            except json.JSONDecodeError:
                continue  # a line torn by a crash while it was written: never sent
            if isinstance(body, dict) and body.get("seq") == len(out):
                out.append(body)
        return out

    def acked(self) -> set[int]:
        if not self._acked.exists():
            return set()
        return {int(x) for x in self._acked.read_text(encoding="ascii").split() if x.isdigit()}

    def ended(self) -> dict[str, Any] | None:
        path = self.dir / "end.json"
        return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None

    @property
    def done(self) -> bool:
        return (self.dir / "done").exists()

    def bytes_on_disk(self) -> int:
        return self._blocks.stat().st_size if self._blocks.exists() else 0


def pending_journals(root: Path) -> list[SessionJournal]:
    """Journals under ``root`` that still have something to send, oldest session first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = []
    for d in root.iterdir():
        name = d.name
        if d.is_dir() and name.startswith("session-") and name[8:].isdigit():
            j = SessionJournal(root, int(name[8:]))
            if not j.done:
                found.append(j)
    return sorted(found, key=lambda j: j.session_id)
