"""What the console shows, gathered on the manager's thread and published onto the board.

It runs only inside the manager's own calls (a state listener, a step hook, the operator
input's poll), so it reads the manager and the HAL devices from the thread that drives them.
It never commands a device; the camera is read only between steps or in a wait state, when the
robots are at rest, and only while a console client looks at the depth picture.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from cell.console.board import StatusBoard
from cell.execution.packml import COMMAND_TRANSITIONS, Command
from cell.hal import HalError

log = logging.getLogger(__name__)

#: At most this often a status is published between state changes, s of wall time.
PERIOD_S = 0.1
#: A depth picture at most this often, s, and only while a client asked for one within
#: ``DEPTH_INTEREST_S``: each capture renders the emulated camera (or reads the real one).
DEPTH_PERIOD_S = 2.0
DEPTH_INTEREST_S = 10.0
#: Journal records the event stream leaves out (one per motion start; intents).
QUIET_KINDS = ("motion", "intent")
REGISTRATION_KEYS = ("estimated", "camera_only", "fitness", "rmse_mm", "touch_points",
                     "touch_rmse_mm", "replanned", "time_s")  # fmt: skip


class Publisher:
    """Publishes a manager's status onto a board.

    Args:
        board: Where statuses go.
        manager: The running ``ExecutionManager``.
        plan_dir: The bundle the run executes (its ``layout.png``, ``registration.json``).
        console_input: The run's ``ConsoleInput`` (whether the run is attended, tickets).
    """

    def __init__(self, board: StatusBoard, manager, plan_dir: Path, console_input) -> None:
        self.board, self.manager, self.input = board, manager, console_input
        self.plan_dir = Path(plan_dir)
        self.layout = self.plan_dir / "layout.png"
        self.registration = None
        reg = self.plan_dir / "registration.json"
        if reg.is_file():
            try:
                d = json.loads(reg.read_text())
                self.registration = {k: d[k] for k in REGISTRATION_KEYS if k in d}
            except (OSError, ValueError) as exc:
                log.warning("console: %s unreadable: %s", reg, exc)
        self._step = None
        self._last = -1e9
        self._state_wall_s = time.time()
        self._journal_seen = len(manager.journal.records)
        self._forces_seen: tuple[str, int] | None = None
        self._last_force: float | None = None
        self._depth_at = -1e9
        self._depth_for: int | None = None  # the intervention a depth picture was taken for
        self.running = False

    def install(self) -> None:
        """Hook into the manager: its state changes, its steps, its operator polls."""
        m = self.manager
        m.sm.add_listener(self._on_transition)
        m.step_hooks.append(self._on_step)
        self.input.on_poll.append(self._on_poll)
        self.running = True
        self.publish(force=True)

    def finish(self) -> None:
        """The run returned: publish its last status, marked not running."""
        self.running = False
        self.publish(force=True)

    # -- hooks (the manager's thread) ------------------------------------------------------

    def _on_transition(self, old, new, cause: str) -> None:
        self._state_wall_s = time.time()
        self.publish(force=True)

    def _on_step(self, step, t_s: float) -> None:
        self._step = step
        self._maybe_depth()
        self.publish(force=True)

    def _on_poll(self) -> None:
        m = self.manager
        if m.sm.state.wait:
            self._maybe_depth()
        self.publish()

    # -- the status --------------------------------------------------------------------------

    def publish(self, force: bool = False) -> None:
        """Publish the status if ``PERIOD_S`` has passed since the last one (or ``force``)."""
        now = time.monotonic()
        if not force and now - self._last < PERIOD_S:
            return
        self._last = now
        try:
            status = self.status()
            events = self._new_events()
        except Exception:  # the console must never stop the run
            log.exception("console: status failed")
            return
        self.board.publish(status, events)

    def status(self) -> dict:
        """The status as plain JSON values."""
        m = self.manager
        state = m.sm.state
        step = self._step
        iv = m.open_intervention
        depth = self.board.depth()
        done = m.journal.completed_steps()
        return {
            "running": self.running,
            "attended": bool(self.input.attended),
            "handed": self.input.handed,
            "wall_s": time.time(),
            "t_s": round(m.elapsed_s(), 3),
            "state": state.value,
            "state_wall_s": self._state_wall_s,
            "allowed": [c.value for c in Command if (state, c) in COMMAND_TRANSITIONS],
            "stage": step.stage if step is not None else None,
            "stages": m.program.stages,
            "step": step.id if step is not None else None,
            "step_kind": step.kind if step is not None else None,
            "steps_done": len(done),
            "steps_total": len(m.program.steps),
            "devices": self._devices(),
            "roller_force_n": self._force(),
            "commanded_force_n": m.program.drape_force_n,
            "heater": self._heater(),
            "intervention": self._intervention(iv),
            "interventions": len(m.record.interventions),
            "registration": self.registration,
            "depth_url": f"/api/depth.png?n={depth[0]}" if depth else None,
            "layout_url": "/api/layout.png" if self.layout.is_file() else None,
        }

    def _devices(self) -> list[dict]:
        cell = self.manager.cell
        rows = [(f"{r} robot", d) for r, d in cell.robots.items()]
        rows += [(f"{r} gripper", d) for r, d in cell.grippers.items()]
        rows += [("heater", cell.heater), ("camera", cell.camera)]
        out = []
        for role, d in rows:
            row = {"name": d.name, "kind": d.kind, "role": role, "state": d.state.value,
                   "fault": str(d.fault) if d.fault is not None else None}  # fmt: skip
            if d.kind == "robot":
                try:
                    row["moving"] = bool(d.motion_status().moving)
                except HalError:
                    row["moving"] = None
            elif d.kind == "gripper":
                try:
                    row["grip"] = d.grip_state().value
                except HalError:
                    row["grip"] = None
            out.append(row)
        return out

    def _force(self) -> float | None:
        """The roller's latest force sample while a stroke rolls, N (None otherwise)."""
        step = self._step
        samples = self.manager.monitor.forces.get(step.id) if step is not None else None
        if not samples:
            return None
        seen = (step.id, len(samples))
        if seen != self._forces_seen:
            self._forces_seen = seen
            self._last_force = round(float(samples[-1]), 3)
            return self._last_force
        return None

    def _heater(self) -> dict:
        h = self.manager.cell.heater
        out = {"min_setpoint_c": h.limits.min_setpoint_c, "max_setpoint_c": h.limits.max_setpoint_c}
        try:
            out.update(temperature_c=round(h.temperature_c(), 2), setpoint_c=h.setpoint_c(),
                       enabled=h.is_enabled())  # fmt: skip
        except HalError:
            out.update(temperature_c=None, setpoint_c=None, enabled=None)
        return out

    def _intervention(self, iv) -> dict | None:
        if iv is None:
            return None
        d = iv.to_json()
        ev = Path(iv.evidence) if iv.evidence else None
        d["evidence_url"] = (f"/api/evidence/{ev.name}"
                             if ev is not None and ev.parent == self.manager.evidence_dir
                             else None)  # fmt: skip
        return d

    def _new_events(self) -> list[dict]:
        recs = self.manager.journal.records
        new, self._journal_seen = recs[self._journal_seen:], len(recs)
        return [r for r in new if r.get("kind") not in QUIET_KINDS]

    # -- the depth picture ---------------------------------------------------------------------

    def _maybe_depth(self) -> None:
        now = time.monotonic()
        if now - self.board.depth_wanted_s > DEPTH_INTEREST_S:
            return
        iv = self.manager.open_intervention
        fresh_iv = iv is not None and self._depth_for != iv.id
        if not fresh_iv and now - self._depth_at < DEPTH_PERIOD_S:
            return
        self._depth_at = now
        self._depth_for = iv.id if iv is not None else None
        try:
            frame = self.manager.cell.camera.capture()
        except HalError as exc:
            log.info("console: no depth picture: %s", exc)
            return
        self.board.put_depth(depth_png(frame.depth_m))


def depth_png(depth_m: np.ndarray, max_width: int = 480) -> bytes:
    """A depth image as a colour PNG: near is bright, no measurement is black."""
    import cv2

    d = np.asarray(depth_m, np.float32)
    valid = np.isfinite(d) & (d > 0)
    img = np.zeros(d.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        scale = 255.0 / max(float(hi - lo), 1e-6)
        img[valid] = np.clip(255 - (d[valid] - lo) * scale, 1, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(img, cv2.COLORMAP_VIRIDIS)
    rgb[~valid] = 0
    if rgb.shape[1] > max_width:
        h = round(rgb.shape[0] * max_width / rgb.shape[1])
        rgb = cv2.resize(rgb, (max_width, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", rgb)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
