"""The console's HTTP server: the control API and the web page, on a thread of a running run.

It reads only the board and queues commands through the run's ``ConsoleInput``; it never
touches the manager or a device. Bound to loopback it serves anyone on this machine; bound to
any other address it serves only requests carrying its token.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import os
import re
import secrets
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles

from cell.console.board import StatusBoard
from cell.console.commands import CommandError, ConsoleInput, check_command
from plans.errors import LayupError

log = logging.getLogger(__name__)

CONSOLE_FILE = "console.json"
STATIC = Path(__file__).parent / "static"
#: How often an event stream looks at the board, s; a status waits at most this long.
STREAM_POLL_S = 0.02
STREAM_KEEPALIVE_S = 10.0
#: How long ``POST /api/command?wait=S`` may wait for the command to take effect, s.
MAX_WAIT_S = 10.0
SETTLE_S = 0.15
_EVIDENCE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a bind address) is reachable from this machine only."""
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080``, ``0.0.0.0:0``; port 0 for a free one) -> ``(host, port)``."""
    m = re.fullmatch(r"\[([^\]]+)\]:(\d+)|([^:\[\]]+):(\d+)", text.strip())
    if not m:
        raise LayupError(f"--console {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080 or "
                         "0.0.0.0:8080 (port 0 picks a free one)")  # fmt: skip
    host, port = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
    if not 0 <= int(port) <= 65535:
        raise LayupError(f"--console {text!r}: port {port} is not in 0-65535")
    return host, int(port)


def create_app(board: StatusBoard, commands: ConsoleInput, evidence_dir: Path, plan_dir: Path,
               token: str | None = None, loopback: bool = True):  # fmt: skip
    """The FastAPI application of one run's console."""
    app = FastAPI(title="layup console", docs_url=None, redoc_url=None, openapi_url=None)
    no_cache = {"Cache-Control": "no-store"}

    def error(code: int, message: str, **extra) -> JSONResponse:
        return JSONResponse({"error": message, **extra}, status_code=code, headers=no_cache)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        if loopback:
            # A page elsewhere must not reach a loopback console through a name it controls.
            host = (request.headers.get("host") or "").rsplit(":", 1)[0].strip("[]")
            if host not in _LOOPBACK_NAMES and not is_loopback(host):
                return error(403, f"host {host!r} is not this machine's loopback")
        if token is not None:
            given = request.query_params.get("token") or request.cookies.get(_cookie(request), "")
            auth = request.headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                given = auth[7:].strip()
            if not secrets.compare_digest(given.encode(), token.encode()):
                r = error(401, "this console needs its token (printed by 'layup run', kept in "
                          f"RUN_DIR/{CONSOLE_FILE}): header 'Authorization: Bearer TOKEN' or "
                          "?token=TOKEN")  # fmt: skip
                r.headers["WWW-Authenticate"] = "Bearer"
                return r
        return await call_next(request)

    @app.get("/")
    def index(request: Request):
        r = FileResponse(STATIC / "index.html", headers=no_cache)
        if token is not None:
            # The page's own assets, pictures and stream then carry the token by themselves;
            # SameSite keeps other sites' pages from sending it.
            r.set_cookie(_cookie(request), token, httponly=True, samesite="strict")
        return r

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/api/status")
    def status():
        return JSONResponse(board.status(), headers=no_cache)

    @app.get("/api/history")
    def history():
        return JSONResponse(board.history(), headers=no_cache)

    @app.post("/api/command")
    async def command(request: Request, wait: float = 0.0):
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            # Also keeps other web pages out: they cannot send JSON without asking first.
            return error(415, f"send the command as application/json, not {ctype or 'nothing'}")
        try:
            body = json.loads(await request.body() or b"null")
        except ValueError as exc:
            return error(400, f"the body is not JSON: {exc}")
        if not isinstance(body, dict) or "name" not in body:
            return error(422, 'expected {"name": COMMAND, "args": {...}}')
        unknown = sorted(set(body) - {"name", "args"})
        if unknown:
            return error(422, f"unexpected field {unknown[0]!r}; expected name and args")
        snap = board.status()
        try:
            cmd = check_command(body["name"], body.get("args"), snap)
        except CommandError as exc:
            return error(exc.status_code, str(exc), state=snap.get("state"))
        out = {"accepted": True, "command": cmd.name, "args": cmd.args,
               "state": snap["state"], "note": None}  # fmt: skip
        if cmd.name == "estop" and "Abort" not in snap.get("allowed", ()):
            out["note"] = f"already {snap['state']}: nothing moves"
            return JSONResponse(out, status_code=202, headers=no_cache)
        ticket = commands.send(cmd)
        if wait > 0:
            out["state"] = await asyncio.to_thread(_settled, board, ticket, snap["seq"],
                                                   min(wait, MAX_WAIT_S))  # fmt: skip
        return JSONResponse(out, status_code=202, headers=no_cache)

    @app.get("/api/events")
    async def events(request: Request, depth: int = 1):
        async def stream():
            if depth:
                board.depth_wanted_s = time.monotonic()
            snap = board.status()
            seq, last_id = snap.get("seq", 0), 0
            yield _sse("history", board.history())
            yield _sse("status", snap)
            for ev in board.events_after(0)[-50:]:
                last_id = ev["id"]
                yield _sse("event", ev)
            quiet = time.monotonic()
            while True:
                await asyncio.sleep(STREAM_POLL_S)
                if depth:
                    board.depth_wanted_s = time.monotonic()
                for ev in board.events_after(last_id):
                    last_id = ev["id"]
                    yield _sse("event", ev)
                if board.seq != seq:
                    snap = board.status()
                    seq = snap["seq"]
                    quiet = time.monotonic()
                    yield _sse("status", snap)
                    if not snap.get("running"):
                        yield _sse("end", {"state": snap.get("state")})
                        return
                elif time.monotonic() - quiet > STREAM_KEEPALIVE_S:
                    quiet = time.monotonic()
                    yield ": keep-alive\n\n"
                    if await request.is_disconnected():
                        return

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={**no_cache, "X-Accel-Buffering": "no"})  # fmt: skip

    @app.get("/api/depth.png")
    def depth_png():
        board.depth_wanted_s = time.monotonic()
        d = board.depth()
        if d is None:
            return error(404, "no depth picture yet: one is taken between steps or in a wait "
                         "state while the console is open")  # fmt: skip
        return Response(d[1], media_type="image/png", headers=no_cache)

    @app.get("/api/layout.png")
    def layout_png():
        p = Path(plan_dir) / "layout.png"
        if not p.is_file():
            return error(404, f"the plan bundle {plan_dir} has no layout.png")
        return FileResponse(p, media_type="image/png")

    @app.get("/api/evidence/{name}")
    def evidence(name: str):
        p = Path(evidence_dir) / name
        if not _EVIDENCE_NAME.match(name) or not p.is_file():
            return error(404, f"no evidence picture {name!r}")
        return FileResponse(p)

    return app


def _cookie(request) -> str:
    # One per port: cookies do not tell ports apart, and two runs may serve on one machine.
    return f"layup_console_{request.url.port}"


def _settled(board: StatusBoard, ticket: int, seq: int, timeout_s: float) -> str | None:
    """The state once the manager took command ``ticket`` and the state settled.

    Settled: not an acting state, and unchanged for ``SETTLE_S`` (an Unhold refused on the
    way goes Unholding, Execute, Holding, Held in one go).
    """
    end = time.monotonic() + timeout_s
    state, since = None, None
    while (now := time.monotonic()) < end:
        board.wait_newer(seq, min(0.05, end - now))
        snap = board.status()
        seq = snap.get("seq", seq)
        if not snap.get("running"):
            return snap.get("state")
        if snap.get("handed", 0) >= ticket and snap["state"] not in _ACTING:
            if since is None or snap["state"] != state:
                state, since = snap["state"], time.monotonic()
            elif time.monotonic() - since >= SETTLE_S:
                return state
        else:
            since = None
    return board.status().get("state")


_ACTING = ("Resetting", "Starting", "Completing", "Holding", "Unholding", "Suspending",
           "Unsuspending", "Stopping", "Aborting", "Clearing")  # fmt: skip


def _sse(event: str, data) -> str:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


@dataclass
class ConsoleOptions:
    """How ``layup run`` serves its console.

    Attributes:
        host: Bind address; anything but loopback needs the token.
        port: TCP port; 0 picks a free one.
        attended: Wait states wait for a person at the console instead of returning.
    """

    host: str = "127.0.0.1"
    port: int = 0
    attended: bool = False


class RunConsole:
    """One run's console: wraps its operator input, serves while the manager runs.

    Use: ``operator = console.wrap(operator)`` before building the manager, then
    ``console.start(manager, plan_dir)`` and, whatever happens, ``console.stop()``.
    """

    def __init__(self, options: ConsoleOptions, run_dir: Path) -> None:
        self.options = options
        self.run_dir = Path(run_dir)
        self.loopback = is_loopback(options.host)
        self.token = None if self.loopback else secrets.token_urlsafe(24)
        self.board = StatusBoard()
        self.input: ConsoleInput | None = None
        self.publisher = None
        self.url: str | None = None
        self._server: ServerThread | None = None

    def wrap(self, operator) -> ConsoleInput:
        """The run's operator input, with the console's commands merged in."""
        self.input = ConsoleInput(operator, attended=self.options.attended)
        return self.input

    def start(self, manager, plan_dir: Path) -> None:
        """Publish ``manager``'s status and serve the console; write ``console.json``."""
        from cell.console.publisher import Publisher

        if self.input is None:
            raise RuntimeError("RunConsole.wrap() the operator input before start()")
        self.input.journal = manager.journal
        self.input.heater = manager.cell.heater
        self.publisher = Publisher(self.board, manager, plan_dir, self.input)
        self.publisher.install()
        app = create_app(self.board, self.input, manager.evidence_dir, plan_dir, self.token,
                         self.loopback)  # fmt: skip
        self._server = ServerThread(app, self.options.host, self.options.port)
        port = self._server.port
        self.url = f"http://{_url_host(self.options.host, local=True)}:{port}"
        shown = f"http://{_url_host(self.options.host, local=False)}:{port}/"
        info = {"url": self.url, "live": True, "pid": os.getpid(), "bind": self.options.host,
                "port": port, "attended": self.options.attended, "started_wall_s": time.time()}
        if self.token:
            info["token"] = self.token
            print(f"layup run: console at {shown}?token={self.token} (any request without this "
                  "token is refused)", file=sys.stderr)  # fmt: skip
        else:
            print(f"layup run: console at {shown}", file=sys.stderr)
        self._write(info)

    def stop(self) -> None:
        """Publish the last status, let the streams end, stop serving, mark ``console.json``."""
        if self.publisher is not None:
            self.publisher.finish()
        if self._server is not None:
            time.sleep(3 * STREAM_POLL_S)  # the streams send their last status and end
            self._server.stop()
            self._server = None
        p = self.run_dir / CONSOLE_FILE
        try:
            info = json.loads(p.read_text())
        except (OSError, ValueError):
            return
        info.update(live=False, ended_wall_s=time.time(), state=self.board.status().get("state"))
        info.pop("token", None)
        self._write(info)

    def _write(self, info: dict) -> None:
        p = self.run_dir / CONSOLE_FILE
        tmp = p.with_suffix(".tmp")
        # The token is a password: only this user may read it.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(info, indent=1) + "\n")
        os.replace(tmp, p)


class ServerThread:
    """An ASGI app served by uvicorn on a daemon thread, on a socket bound before it starts.

    Binding first gives the port at once (port 0: a free one) and a bind error as a one-line
    ``LayupError`` on the caller's thread.
    """

    def __init__(self, app, host: str, port: int = 0) -> None:
        import uvicorn

        sock = _bind(host, port)
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off",
                                timeout_graceful_shutdown=1)  # fmt: skip
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]},
                                        name="layup-console", daemon=True)  # fmt: skip
        self._thread.start()
        t_end = time.monotonic() + 10.0
        while not self._server.started and self._thread.is_alive() and time.monotonic() < t_end:
            time.sleep(0.01)
        if not self._server.started:
            self.stop()
            raise LayupError(f"the console did not start on {host}:{self.port}")

    def stop(self) -> None:
        """Stop serving (open streams get a second to end); harmless twice."""
        self._server.should_exit = True
        self._thread.join(timeout=5.0)


def _bind(host: str, port: int) -> socket.socket:
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError as exc:
        raise LayupError(f"--console {host}:{port}: cannot listen there "
                         f"({exc.strerror or exc})") from None  # fmt: skip
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def _url_host(host: str, local: bool) -> str:
    """How a client reaches a server bound to ``host`` (from this machine if ``local``)."""
    wildcard = host in ("0.0.0.0", "::", "")
    if wildcard:
        host = ("::1" if host == "::" else "127.0.0.1") if local else socket.gethostname()
    return f"[{host}]" if ":" in host else host
