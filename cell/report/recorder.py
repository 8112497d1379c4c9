"""What a run's journal does not keep: telemetry and pictures of the cell against time.

A ``Recorder`` is hooked into an ``ExecutionManager``; at a modest rate it appends the PackML
state, stage, roller force, heater temperature and device states to ``telemetry.jsonl`` and,
given a picture function, saves pictures of the emulated cell to ``frames/`` for the run's
video. It only reads the cell (HAL reads); a failed read is logged and the run goes on.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TELEMETRY_FILE = "telemetry.jsonl"
FRAMES_DIR = "frames"
#: Telemetry samples per second of cell time.
TELEMETRY_HZ = 5.0
#: Pictures per second of cell time (the video plays them at this rate times its speed-up).
FRAME_HZ = 2.0


class FrameRecorder:
    """Saves a picture of the cell every ``1 / rate_hz`` s of cell time to ``frames/``.

    Frames are numbered JPEG files (a run cut midway keeps every frame written; a resumed run
    numbers on), each listed with its times in ``frames/index.jsonl``.

    Args:
        run_dir: The run folder.
        picture: Returns the picture now, uint8 (H, W, 3).
        rate_hz: Pictures per second of cell time.
    """

    def __init__(self, run_dir: Path, picture: Callable[[], np.ndarray],
                 rate_hz: float = FRAME_HZ) -> None:  # fmt: skip
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, not {rate_hz}")
        self.dir = Path(run_dir) / FRAMES_DIR
        self.dir.mkdir(parents=True, exist_ok=True)
        self.picture = picture
        self.period_s = 1.0 / rate_hz
        self._next_s = -np.inf
        self.count = len(list(self.dir.glob("*.jpg")))
        self.failed = False
        self._index = open(self.dir / "index.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    def due(self, t_s: float) -> bool:
        """Whether a picture is due at cell time ``t_s``."""
        return not self.failed and t_s >= self._next_s

    def capture(self, t_s: float, clock_s: float, caption: str = "") -> None:
        """Take and save one picture (the first failure stops the frames, with a warning)."""
        from PIL import Image

        self._next_s = max(self._next_s + self.period_s, t_s)
        try:
            img = np.asarray(self.picture(), dtype=np.uint8)
        except Exception as exc:  # noqa: BLE001 - a picture must never stop a run
            log.warning("no more pictures of the cell: %s", exc)
            self.failed = True
            return
        name = f"{self.count:05d}.jpg"
        Image.fromarray(img).save(self.dir / name, quality=85)
        self.count += 1
        self._index.write(json.dumps({"file": name, "t_s": round(t_s, 3),
                                      "clock_s": round(clock_s, 3), "caption": caption}) + "\n")
        self._index.flush()

    def close(self) -> None:
        """Close the index (idempotent)."""
        if not self._index.closed:
            self._index.close()


class Recorder:
    """Samples a running cell into ``RUN_DIR/telemetry.jsonl`` (and pictures into ``frames/``).

    One line per sample: ``t_s`` (device time since this invocation's manager started, the
    clock of the journal's ``t_s``), ``clock_s`` (the device clock), ``wall_s``, ``state``,
    ``stage``, ``step``, ``force_n`` (the roller's contact force along its pressing axis, N),
    ``heater_c`` and ``setpoint_c`` (air temperature and set-point, deg C), ``devices``
    (name -> lifecycle state). A sample is also taken at every PackML transition.

    Args:
        run_dir: The run folder.
        picture: Returns a picture of the cell, uint8 (H, W, 3); None records no frames.
        rate_hz: Telemetry samples per second of cell time.
        frame_hz: Pictures per second of cell time.
    """

    def __init__(self, run_dir: Path, picture: Callable[[], np.ndarray] | None = None,
                 rate_hz: float = TELEMETRY_HZ, frame_hz: float = FRAME_HZ) -> None:  # fmt: skip
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, not {rate_hz}")
        self.run_dir = Path(run_dir)
        self.period_s = 1.0 / rate_hz
        self.frames = FrameRecorder(self.run_dir, picture, frame_hz) if picture else None
        self.manager = None
        self.samples = 0
        self._next_s = -np.inf
        self._step = None
        self._file = open(self.run_dir / TELEMETRY_FILE, "a", encoding="utf-8")  # noqa: SIM115

    def install(self, manager) -> Recorder:
        """Hook into ``manager``'s steps, control ticks and state transitions; returns self."""
        self.manager = manager
        manager.step_hooks.append(self._on_step)
        manager.tick_hooks.append(self._on_tick)
        manager.sm.add_listener(self._on_transition)
        return self

    def _on_step(self, step, clock_s: float) -> None:
        self._step = step
        self.tick(self.manager, clock_s, force=True)

    def _on_tick(self, step, clock_s: float) -> None:
        self._step = step
        self.tick(self.manager, clock_s)

    def _on_transition(self, old, new, cause: str) -> None:
        if self.manager is not None:
            self.tick(self.manager, self.manager.cell.clock.now_s(), force=True)

    def tick(self, manager, clock_s: float, force: bool = False) -> None:
        """Take a sample at device time ``clock_s`` if one is due (or ``force``)."""
        t_s = manager.elapsed_s()
        if self.frames is not None and self.frames.due(t_s):
            self.frames.capture(t_s, clock_s, self._caption(manager, t_s))
        if not force and t_s < self._next_s:
            return
        self._next_s = max(self._next_s + self.period_s, t_s) if not force else self._next_s
        if self._file.closed:
            return
        row = {"t_s": round(t_s, 4), "clock_s": round(clock_s, 4), "wall_s": time.time(),
               "state": manager.sm.state.value, **self._read(manager)}  # fmt: skip
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        self.samples += 1

    def _read(self, manager) -> dict:
        cell, step = manager.cell, self._step
        out: dict = {"stage": getattr(step, "stage", None), "step": getattr(step, "id", None)}
        try:
            out["force_n"] = round(max(0.0, -float(
                cell.robots["drape"].external_wrench().force_n[2])), 3)
        except Exception as exc:  # noqa: BLE001 - a failed read is a gap, not a stop
            log.debug("telemetry: no roller force: %s", exc)
            out["force_n"] = None
        try:
            out["heater_c"] = round(float(cell.heater.temperature_c()), 3)
            out["setpoint_c"] = round(float(cell.heater.setpoint_c()), 3)
        except Exception as exc:  # noqa: BLE001
            log.debug("telemetry: no heater reading: %s", exc)
            out["heater_c"] = out["setpoint_c"] = None
        out["devices"] = {d.name: d.state.value for d in cell.devices()}
        return out

    def _caption(self, manager, t_s: float) -> str:
        step = self._step
        where = f"stage {step.stage}, {step.id}" if step is not None else "setup"
        return f"{t_s:6.1f} s  {manager.sm.state.value}  {where}"

    def close(self) -> None:
        """Close the files (idempotent)."""
        if not self._file.closed:
            self._file.close()
        if self.frames is not None:
            self.frames.close()
