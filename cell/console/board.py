"""The board between a running manager and the console server: snapshots, events, history.

The manager's thread writes it, the server's threads read it; every access holds one lock and
copies out, so a reader never sees a half-written status. It knows nothing of HTTP.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

#: Events kept for a page that connects late; history samples kept for its plots.
EVENTS_KEPT = 200
HISTORY_KEPT = 3000


class StatusBoard:
    """The latest status of a run, its recent events and a history of force and temperature.

    ``seq`` counts publications: a reader waits for it to grow (:meth:`wait_newer`).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._status: dict[str, Any] = {"state": None, "running": False}
        self._seq = 0
        self._events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self._event_id = 0
        self._history: deque[tuple[float, float | None, float | None]] = deque(
            maxlen=HISTORY_KEPT
        )
        self._depth: tuple[int, bytes] | None = None
        #: Wall time (``time.monotonic``) when a client last asked for depth images.
        self.depth_wanted_s = -1e9

    # -- writer (the manager's thread) -------------------------------------------------------

    def publish(self, status: dict[str, Any], events: list[dict] = ()) -> None:
        """Replace the status and append ``events``; wake every waiting reader."""
        with self._changed:
            self._seq += 1
            self._status = {**status, "seq": self._seq}
            for ev in events:
                self._event_id += 1
                self._events.append({**ev, "id": self._event_id})
            self._history.append((status.get("t_s"), status.get("roller_force_n"),
                                  (status.get("heater") or {}).get("temperature_c")))  # fmt: skip
            self._changed.notify_all()

    def put_depth(self, png: bytes) -> int:
        """Store the latest depth picture; returns its number."""
        with self._lock:
            n = (self._depth[0] + 1) if self._depth else 1
            self._depth = (n, png)
            return n

    # -- readers (the server's threads) --------------------------------------------------------

    @property
    def seq(self) -> int:
        """How many statuses have been published."""
        with self._lock:
            return self._seq

    def status(self) -> dict[str, Any]:
        """The latest status (a copy)."""
        with self._lock:
            return dict(self._status)

    def events_after(self, event_id: int) -> list[dict]:
        """The kept events newer than ``event_id``, oldest first."""
        with self._lock:
            return [e for e in self._events if e["id"] > event_id]

    def history(self) -> dict[str, list]:
        """Device time, roller force and heater temperature at each publication, as columns."""
        with self._lock:
            rows = list(self._history)
        return {"t_s": [r[0] for r in rows], "roller_force_n": [r[1] for r in rows],
                "temperature_c": [r[2] for r in rows]}  # fmt: skip

    def depth(self) -> tuple[int, bytes] | None:
        """The latest depth picture ``(number, PNG bytes)``, if one was taken."""
        with self._lock:
            return self._depth

    def wait_newer(self, seq: int, timeout_s: float) -> bool:
        """Block until a status newer than ``seq`` is published; False on timeout."""
        with self._changed:
            return self._changed.wait_for(lambda: self._seq > seq, timeout=timeout_s)
