"""``layup ctl RUN_DIR COMMAND [ARGS]``: the operator console's API from a terminal or a script.

It finds the console of the run in ``RUN_DIR`` through ``RUN_DIR/console.json`` and does what
the page does: status, every command, and ``watch`` (the live stream). Refusals are one line
and exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request
from pathlib import Path

from plans.errors import LayupError

#: Commands and how many arguments each takes on this command line.
ARITY = {
    "status": 0, "watch": 0, "reset": 0, "start": 0, "hold": 0, "unhold": 0, "suspend": 0,
    "unsuspend": 0, "stop": 0, "abort": 0, "clear": 0, "acknowledge": 0, "estop": 0,
    "release": 0, "shift": 4, "heater": 1,
}  # fmt: skip
USAGE = {"shift": "shift grasp1|grasp2 DX_MM DY_MM DZ_MM", "heater": "heater SETPOINT_C"}


class Refused(LayupError):
    """The console refused the request (the one line is its reason)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``layup ctl``."""
    p = sub.add_parser(
        "ctl",
        help="command a running 'layup run' through its console: status, hold, shift, watch ...",
        description="Talk to the operator console of the run in RUN_DIR (found through "
        "RUN_DIR/console.json). COMMAND is status, watch, a PackML command (reset, start, "
        "hold, unhold, suspend, unsuspend, stop, abort, clear), acknowledge, estop (an Abort: "
        "robots braked, heater off), release (stop attending: the run returns at its next "
        "wait state), 'shift grasp1|grasp2 DX DY DZ' (mm) or 'heater SETPOINT_C'. A refused "
        "command prints its reason and exits 2.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run's folder (its --out)")
    p.add_argument("ctl_command", metavar="COMMAND", help="what to do (see above)")
    p.add_argument("args", nargs="*", metavar="ARG", help="shift: ROBOT DX DY DZ; heater: C")
    p.add_argument("--json", action="store_true", help="print the answers as JSON")
    p.add_argument("--no-wait", action="store_true",
                   help="return once the command is accepted, without waiting for its state")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="how long to wait for the console, s (default 10)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handle ``layup ctl``."""
    name = args.ctl_command.strip().lower()
    if name not in ARITY:
        raise LayupError(f"unknown command {args.ctl_command!r}; one of {', '.join(ARITY)}")
    if len(args.args) != ARITY[name]:
        raise LayupError(f"{name} takes {ARITY[name]} argument(s): "
                         f"layup ctl RUN_DIR {USAGE.get(name, name)}")  # fmt: skip
    console = Console.of_run(Path(args.run_dir), args.timeout)
    try:
        if name == "status":
            s = console.get("/api/status")
            print(json.dumps(s, indent=1) if args.json else format_status(s))
        elif name == "watch":
            return watch(console, args.json)
        else:
            cmd = {"name": name, "args": command_args(name, args.args)}
            answer = console.post("/api/command", cmd, wait=0 if args.no_wait else 5)
            if args.json:
                print(json.dumps(answer, indent=1))
            else:
                note = f" ({answer['note']})" if answer.get("note") else ""
                print(f"{name}: accepted; state {answer.get('state')}{note}")
    except Refused as exc:
        if args.json:
            print(json.dumps({"accepted": False, "error": str(exc)}))
        print(f"layup ctl: refused: {exc}", file=sys.stderr)
        return 2
    return 0


def command_args(name: str, words: list[str]) -> dict:
    """The API's arguments from the command line's (millimetres to metres)."""
    try:
        if name == "shift":
            robot, *mm = words
            return {"robot": robot, **{k: float(v) / 1000.0
                                       for k, v in zip(("dx_m", "dy_m", "dz_m"), mm, strict=True)}}
        if name == "heater":
            return {"setpoint_c": float(words[0])}
    except ValueError as exc:
        raise LayupError(f"{name}: {exc}; usage: layup ctl RUN_DIR {USAGE[name]}") from None
    return {}


class Console:
    """The console of one run: its URL and token, from ``console.json``."""

    def __init__(self, url: str, token: str | None, timeout_s: float) -> None:
        self.url, self.token, self.timeout_s = url.rstrip("/"), token, timeout_s

    @classmethod
    def of_run(cls, run_dir: Path, timeout_s: float = 10.0) -> Console:
        """The console of the run in ``run_dir``; refuses a folder without a live one."""
        p = run_dir / "console.json"
        if not p.is_file():
            raise LayupError(f"{run_dir} has no console.json: no run there served a console "
                             "(it was run with --no-console, or has not started yet)")
        try:
            info = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise LayupError(f"{p}: not readable ({exc})") from None
        if not info.get("live"):
            raise LayupError(f"the run in {run_dir} has ended (in {info.get('state')}); its "
                             "console is closed")  # fmt: skip
        return cls(info["url"], info.get("token"), timeout_s)

    def _request(self, path: str, body: dict | None = None, timeout_s: float | None = None):
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.url + path, data=data, headers=headers)
        try:
            return urllib.request.urlopen(req, timeout=timeout_s or self.timeout_s)
        except urllib.error.HTTPError as exc:
            try:
                message = json.loads(exc.read()).get("error") or exc.reason
            except ValueError:
                message = exc.reason
            raise Refused(f"{message} (HTTP {exc.code})") from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise LayupError(f"cannot reach the console at {self.url} ({reason}); the run "
                             "may have been killed") from None  # fmt: skip

    def get(self, path: str) -> dict:
        """``GET path`` as JSON."""
        with self._request(path) as r:
            return json.loads(r.read())

    def post(self, path: str, body: dict, wait: float = 0.0) -> dict:
        """``POST path`` with a JSON body; ``wait`` s for the command's state."""
        q = f"?wait={wait:g}" if wait else ""
        with self._request(path + q, body, timeout_s=self.timeout_s + wait) as r:
            return json.loads(r.read())

    def stream(self):
        """The live event stream: yields ``(event, data)`` until the run ends."""
        with self._request("/api/events?depth=0", timeout_s=60.0) as r:
            event, data = "message", []
            for raw in r:
                line = raw.decode("utf-8").rstrip("\r\n")
                if not line:
                    if data:
                        yield event, json.loads("\n".join(data))
                    event, data = "message", []
                elif line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())


def watch(console: Console, as_json: bool) -> int:
    """Print the live stream: state, stage and step changes, and every event."""
    last = None
    try:
        for event, data in console.stream():
            if event == "history":
                continue
            if as_json:
                print(json.dumps({"event": event, "data": data}), flush=True)
                continue
            if event == "status":
                key = (data.get("state"), data.get("stage"), data.get("step"))
                if key != last:
                    last = key
                    print(f"{data.get('t_s', 0):8.2f} s  {data.get('state'):<12} stage "
                          f"{data.get('stage') or '-'}/{data.get('stages')}  step "
                          f"{data.get('step') or '-'}", flush=True)  # fmt: skip
            elif event == "event":
                print(f"{'':8}    {format_event(data)}", flush=True)
            elif event == "end":
                print(f"run ended in {data.get('state')}", flush=True)
                return 0
    except KeyboardInterrupt:
        return 0
    return 0


def format_event(ev: dict) -> str:
    """One journal event on one line."""
    if ev.get("kind") == "done":
        return f"done {ev.get('step')}"
    what = ev.get("what") or ev.get("kind")
    if what == "state":
        return f"state {ev.get('from')} -> {ev.get('state')} ({ev.get('cause')})"
    if what == "intervention":
        iv = ev.get("intervention", {})
        return f"intervention {iv.get('id')} ({iv.get('kind')}): {iv.get('message')}"
    skip = {"seq", "kind", "wall_s", "what", "id"}
    rest = ", ".join(f"{k}={v}" for k, v in ev.items() if k not in skip)
    return f"{what}: {rest}" if rest else str(what)


def format_status(s: dict) -> str:
    """The status for a person at a terminal."""
    lines = [f"state {s.get('state')}  stage {s.get('stage') or '-'}/{s.get('stages')}  step "
             f"{s.get('step') or '-'}  ({s.get('steps_done')}/{s.get('steps_total')} steps, "
             f"cell time {s.get('t_s')} s)"]  # fmt: skip
    lines.append(f"allowed: {', '.join(s.get('allowed') or []) or 'nothing'}"
                 f"{'' if s.get('running') else '  (the run has ended)'}")  # fmt: skip
    for d in s.get("devices", []):
        extra = d.get("fault") or ("moving" if d.get("moving") else d.get("grip") or "")
        lines.append(f"  {d['name']:<20} {d['role']:<16} {d['state']:<12} {extra}")
    h = s.get("heater") or {}
    f = s.get("roller_force_n")
    lines.append(f"heater {h.get('temperature_c')} C (set-point {h.get('setpoint_c')} C); "
                 f"roller force {'-' if f is None else f'{f:.1f} N'}")  # fmt: skip
    iv = s.get("intervention")
    if iv:
        lines.append(f"intervention {iv['id']} ({iv['kind']}): {iv['message']}")
        if iv.get("evidence_url"):
            lines.append(f"  evidence: {iv['evidence_url']}")
    return "\n".join(lines)
