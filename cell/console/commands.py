"""Console commands: checked against the published status, then queued for the manager.

The immediate answer (accepted, refused with the reason, malformed) is decided here on the
board's latest status; the manager decides again when it applies the command, so a command
that raced a state change is refused there (and journalled) rather than applied late.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

from cell.execution.operator import COMMANDS, OperatorCommand
from cell.execution.packml import COMMAND_TRANSITIONS, Command, CommandRefused, PackState
from plans.errors import LayupError

log = logging.getLogger(__name__)

#: What the console accepts: the operator's commands, the emergency stop, and ``release``
#: (nobody attends the run any more: it returns at its next wait state instead of waiting).
CONSOLE_COMMANDS = (*COMMANDS, "estop", "release")
PACKML = {c.value.lower(): c for c in Command}
#: A grasp location moves by at most this along each axis in one shift, m: a larger move is
#: a new grasp plan, not a nudge.
MAX_SHIFT_M = 0.05
SHIFT_KEYS = ("dx_m", "dy_m", "dz_m")


class CommandError(LayupError):
    """A console command refused before it was queued; nothing changed.

    Attributes:
        status_code: 422 malformed (unknown name, bad arguments), 409 not allowed now.
    """

    def __init__(self, status_code: int, message: str) -> None:
        super().__init__(message)
        self.status_code = status_code


def check_command(name, args, status: dict) -> OperatorCommand:
    """The command ``name(args)`` if ``status`` allows it now.

    Args:
        name: The command's name (any case).
        args: Its arguments: ``shift``: ``robot``, ``dx_m``, ``dy_m``, ``dz_m`` (missing axes
            are 0); ``heater``: ``setpoint_c``; nothing for the others.
        status: The board's latest status.

    Raises:
        CommandError: 422 if malformed, 409 if the current state does not allow it.
    """
    if not isinstance(name, str) or name.strip().lower() not in CONSOLE_COMMANDS:
        raise CommandError(422, f"unknown command {name!r}; known: {', '.join(CONSOLE_COMMANDS)}")
    name = name.strip().lower()
    if args is None:
        args = {}
    if not isinstance(args, dict):
        raise CommandError(422, f"{name}: args must be an object, got {type(args).__name__}")
    parsed = _parse_args(name, dict(args), status)
    _check_allowed(name, parsed, status)
    return OperatorCommand(name, parsed)


def _number(name: str, key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CommandError(422, f"{name}: {key} must be a finite number, got {v!r}")
    return float(v)


def _parse_args(name: str, raw: dict, status: dict) -> dict:
    if name == "shift":
        robot = raw.pop("robot", None)
        if robot not in ("grasp1", "grasp2"):
            raise CommandError(422, f"shift: robot must be grasp1 or grasp2, got {robot!r}")
        out = {"robot": robot}
        for key in SHIFT_KEYS:
            v = _number(name, key, raw.pop(key, 0.0))
            if abs(v) > MAX_SHIFT_M:
                raise CommandError(422, f"shift: {key}={v:g} m is beyond +-{MAX_SHIFT_M:g} m "
                                   f"({MAX_SHIFT_M * 1e3:g} mm); a larger move needs a new "
                                   "grasp plan")  # fmt: skip
            out[key] = v
        extra = "robot, " + ", ".join(SHIFT_KEYS)
    elif name == "heater":
        if "setpoint_c" not in raw:
            raise CommandError(422, "heater: give setpoint_c (deg C)")
        t = _number(name, "setpoint_c", raw.pop("setpoint_c"))
        h = status.get("heater") or {}
        lo, hi = h.get("min_setpoint_c"), h.get("max_setpoint_c")
        if lo is not None and hi is not None and not lo <= t <= hi:
            raise CommandError(422, f"heater: set-point {t:g} C is outside the heater's "
                               f"[{lo:g}, {hi:g}] C")  # fmt: skip
        out = {"setpoint_c": t}
        extra = "setpoint_c"
    else:
        out, extra = {}, "no arguments"
    if raw:
        raise CommandError(422, f"{name} takes {extra}; not {sorted(raw)[0]!r}")
    return out


def _check_allowed(name: str, args: dict, status: dict) -> None:
    state = status.get("state")
    if not status.get("running") or state is None:
        ended = f" (it ended in {state})" if state else ""
        raise CommandError(409, f"the run is not executing{ended}; nothing to command")
    if name in PACKML:
        st, cmd = PackState(state), PACKML[name]
        if (st, cmd) not in COMMAND_TRANSITIONS:
            allowed = tuple(c for c in Command if (st, c) in COMMAND_TRANSITIONS)
            raise CommandError(409, str(CommandRefused(cmd, st, allowed)))
        iv = status.get("intervention")
        if cmd is Command.UNHOLD and iv is not None:
            raise CommandError(409, f"Unhold needs intervention {iv['id']} ({iv['kind']}) "
                               "acknowledged first")  # fmt: skip
    elif name in ("acknowledge", "shift") and status.get("intervention") is None:
        raise CommandError(409, f"{name.capitalize()} needs an open intervention; none is open "
                           f"(state {state})")  # fmt: skip
    elif name == "heater":
        dev = next((d for d in status.get("devices", []) if d["kind"] == "heater"), None)
        if dev is None or dev["state"] != "active":
            raise CommandError(409, f"the heater is {dev['state'] if dev else 'missing'}; a "
                               "set-point needs it active")  # fmt: skip
    elif name == "release" and not status.get("attended"):
        raise CommandError(409, "the run is not attended; nothing to release")


class ConsoleInput:
    """The run's operator input with the console's commands merged in.

    It wraps the run's own input (a script, the emulated operator): the manager polls it as
    before. Polling also gives the console's publisher its turn on the manager's thread. While
    ``attended``, a wait state waits for a person instead of returning.

    An emergency stop goes before everything else queued, which it discards: it becomes the
    PackML Abort (robots braked to rest with a deceleration, heater off; ``manager._aborting``).
    """

    def __init__(self, inner, attended: bool = False) -> None:
        self.inner = inner
        self.attended = attended
        self._lock = threading.Lock()
        self._urgent: list[OperatorCommand] = []
        self._handed = 0
        self._queued = 0
        #: Called on the manager's thread at every poll (the console's publisher).
        self.on_poll: list[Callable[[], None]] = []
        #: The run's journal (what this input drops is recorded there) and heater.
        self.journal = None
        self.heater = None

    def send(self, command: OperatorCommand) -> int:
        """Queue a command (any thread); returns its ticket (see :attr:`handed`)."""
        with self._lock:
            self._queued += 1
            ticket = self._queued
            if command.name == "estop":
                self._urgent.append(command)
            elif command.name == "release":
                self.attended = False
                self._handed = max(self._handed, ticket)  # nothing for the manager to do
            else:
                self.inner.send(command)
        return ticket

    @property
    def handed(self) -> int:
        """Tickets up to this one have been handed to the manager."""
        with self._lock:
            return self._handed

    def poll(self, elapsed_s: float) -> list[OperatorCommand]:
        """The commands due: an emergency stop first; called by the manager's thread."""
        for hook in self.on_poll:
            hook()
        with self._lock:
            urgent, self._urgent = self._urgent, []
            cmds = self.inner.poll(elapsed_s)
            self._handed = self._queued
        if urgent:
            self._note(what="estop", source="console")
            for c in cmds:
                self._refuse(c.name, "discarded by the emergency stop")
            return [OperatorCommand("abort")]
        return [c for c in cmds if self._applicable(c)]

    def _applicable(self, c: OperatorCommand) -> bool:
        # The manager lets a heater error out of a wait state; decide on the live device.
        if c.name != "heater" or self.heater is None:
            return True
        h = self.heater
        if h.state.value != "active":
            self._refuse("heater", f"the heater is {h.state.value}")
            return False
        t, lim = float(c.args["setpoint_c"]), h.limits
        if not lim.min_setpoint_c <= t <= lim.max_setpoint_c:
            self._refuse("heater", f"set-point {t:g} C is outside [{lim.min_setpoint_c:g}, "
                        f"{lim.max_setpoint_c:g}] C")  # fmt: skip
            return False
        return True

    def _refuse(self, command: str, reason: str) -> None:
        log.warning("%s refused: %s", command, reason)
        self._note(what="refused", command=command, reason=reason)

    def _note(self, **fields) -> None:
        if self.journal is not None:
            self.journal.event(**fields)

    @property
    def exhausted(self) -> bool:
        """Nothing more will come: not attended and the wrapped input has nothing left."""
        with self._lock:
            if self._urgent:
                return False
            attended = self.attended
        return not attended and self.inner.exhausted
