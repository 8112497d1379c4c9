"""The console's HTTP server on a real socket, fed by a board without a run behind it: the
token rule, refusals that change nothing, the pictures it serves and the event stream."""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest

from cell.console.board import StatusBoard
from cell.console.commands import ConsoleInput
from cell.console.server import ServerThread, create_app, is_loopback, parse_bind
from cell.execution.operator import OperatorInput
from plans.errors import LayupError

PNG = b"\x89PNG\r\n\x1a\n" + b"0" * 32


def status(state="Execute", **kw):
    s = {"running": True, "state": state, "state_wall_s": time.time(), "intervention": None,
         "attended": True, "allowed": ["Hold", "Suspend", "Stop", "Abort"], "t_s": 1.0,
         "devices": [{"name": "heater", "kind": "heater", "role": "heater", "state": "active"}],
         "heater": {"min_setpoint_c": 15.0, "max_setpoint_c": 60.0, "temperature_c": 40.0},
         "handed": 0}
    s.update(kw)
    return s


@pytest.fixture
def console(tmp_path, request):
    """A served console: ``(base_url, board, input, token)``; param: bind host."""
    host = getattr(request, "param", "127.0.0.1")
    board = StatusBoard()
    board.publish(status())
    inner = OperatorInput()
    ci = ConsoleInput(inner, attended=True)
    (tmp_path / "evidence").mkdir()
    (tmp_path / "evidence" / "s01-standoff.png").write_bytes(PNG)
    (tmp_path / "secret.txt").write_text("no")
    (tmp_path / "plan").mkdir()
    (tmp_path / "plan" / "layout.png").write_bytes(PNG)
    token = None if is_loopback(host) else "t0ken-for-tests"
    app = create_app(board, ci, tmp_path / "evidence", tmp_path / "plan", token,
                     is_loopback(host))
    server = ServerThread(app, host, 0)
    yield f"http://127.0.0.1:{server.port}", board, inner, token
    server.stop()


def own_ip() -> str:
    """This machine's address on its network (not loopback), if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # no packet is sent
            return s.getsockname()[0]
        except OSError:
            return "0.0.0.0"


@pytest.mark.parametrize("console", ["0.0.0.0"], indirect=True)
def test_a_non_loopback_console_serves_nothing_without_its_token(console):
    url, board, inner, token = console
    for path in ("/", "/api/status", "/api/events", "/api/depth.png", "/static/console.js",
                 "/api/evidence/s01-standoff.png", "/api/layout.png"):
        r = httpx.get(url + path, timeout=5)
        assert r.status_code == 401, path
        assert "needs its token" in r.json()["error"]
    bad = {"Authorization": "Bearer wrong"}
    assert httpx.get(url + "/api/status", headers=bad).status_code == 401
    assert httpx.get(url + "/api/status?token=wrong").status_code == 401
    r = httpx.post(url + "/api/command", json={"name": "hold"}, headers=bad)
    assert r.status_code == 401 and inner.poll(1e9) == []
    ok = {"Authorization": f"Bearer {token}"}
    assert httpx.get(url + "/api/status", headers=ok).json()["state"] == "Execute"
    page = httpx.get(url + f"/?token={token}")
    assert page.status_code == 200
    # The page's assets come with the cookie it set; without it they are refused.
    with httpx.Client(cookies=page.cookies) as browser:
        assert browser.get(url + "/static/console.js").status_code == 200
    assert httpx.get(url + "/static/console.js").status_code == 401
    forged = {f"layup_console_{url.rsplit(':', 1)[1]}": "wrong"}
    assert httpx.get(url + "/api/status", cookies=forged).status_code == 401
    r = httpx.post(url + "/api/command", json={"name": "hold"}, headers=ok)
    assert r.status_code == 202 and [c.name for c in inner.poll(1e9)] == ["hold"]


def test_the_machines_own_address_needs_the_token_too(tmp_path):
    ip = own_ip()
    if ip == "0.0.0.0":
        pytest.skip("this machine has no network address besides loopback")
    assert not is_loopback(ip)
    app = create_app(StatusBoard(), ConsoleInput(OperatorInput()), tmp_path, tmp_path,
                     "tok", False)
    server = ServerThread(app, ip, 0)
    try:
        assert httpx.get(f"http://{ip}:{server.port}/api/status").status_code == 401
        assert httpx.get(f"http://{ip}:{server.port}/api/status?token=tok").status_code == 200
    finally:
        server.stop()


def test_a_loopback_console_refuses_a_foreign_host_name(console):
    url, *_ = console
    assert httpx.get(url + "/api/status").status_code == 200
    r = httpx.get(url + "/api/status", headers={"Host": "evil.example:80"})
    assert r.status_code == 403


def test_a_refused_command_changes_nothing_and_says_why(console):
    url, board, inner, _ = console
    board.publish(status("Held", allowed=["Unhold", "Stop", "Abort"]))
    r = httpx.post(url + "/api/command", json={"name": "start"})
    assert r.status_code == 409
    assert r.json() == {"error": "Start is not allowed in Held (allowed there: Unhold, Stop, "
                                 "Abort)", "state": "Held"}
    for body, code, words in [
        ({"name": "shift", "args": {"robot": "grasp9"}}, 422, "grasp1 or grasp2"),
        ({"name": "heater", "args": {"setpoint_c": "hot"}}, 422, "finite number"),
        ({"name": "warp"}, 422, "unknown command 'warp'"),
        ({"args": {}}, 422, '"name"'),
        ({"name": "hold", "when": 3}, 422, "unexpected field 'when'"),
        ({"name": "acknowledge"}, 409, "no"),
    ]:
        r = httpx.post(url + "/api/command", json=body)
        assert r.status_code == code, (body, r.text)
        assert words in r.json()["error"]
    r = httpx.post(url + "/api/command", content=b"{not json",
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and "not JSON" in r.json()["error"]
    r = httpx.post(url + "/api/command", content=json.dumps({"name": "unhold"}),
                   headers={"Content-Type": "text/plain"})
    assert r.status_code == 415
    assert inner.poll(1e9) == []
    assert httpx.post(url + "/api/command", json={"name": "unhold"}).status_code == 202
    assert [c.name for c in inner.poll(1e9)] == ["unhold"]


def test_an_emergency_stop_is_never_refused(console):
    url, board, inner, _ = console
    board.publish(status("Aborted", allowed=["Clear"]))
    r = httpx.post(url + "/api/command", json={"name": "estop"})
    assert r.status_code == 202 and "already Aborted" in r.json()["note"]
    board.publish(status("Held", allowed=["Unhold", "Stop", "Abort"]))
    assert httpx.post(url + "/api/command", json={"name": "estop"}).status_code == 202


def test_pictures_are_served_from_the_run_only(console):
    url, board, *_ = console
    assert httpx.get(url + "/api/evidence/s01-standoff.png").content == PNG
    for name in ("..%2Fsecret.txt", "%2E%2E%2Fsecret.txt", ".hidden", "missing.png"):
        assert httpx.get(url + "/api/evidence/" + name).status_code == 404, name
    assert httpx.get(url + "/api/layout.png").content == PNG
    assert httpx.get(url + "/api/depth.png").status_code == 404
    board.put_depth(PNG)
    r = httpx.get(url + "/api/depth.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"


def test_the_page_needs_nothing_from_the_network(console):
    url, *_ = console
    html = httpx.get(url + "/").text
    js = httpx.get(url + "/static/console.js").text
    assert httpx.get(url + "/static/console.css").status_code == 200
    for text in (html, js):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text


def test_the_stream_sends_status_and_events_then_ends(console):
    url, board, *_ = console
    seen = []
    with httpx.stream("GET", url + "/api/events?depth=0", timeout=10) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in r.iter_lines():
            if line.startswith("event:"):
                event = line[6:].strip()
            elif line.startswith("data:"):
                seen.append((event, json.loads(line[5:])))
                if event == "status" and len([e for e, _ in seen if e == "status"]) == 1:
                    board.publish(status("Holding"), [{"kind": "event", "what": "shift"}])
                    board.publish(status("Held", running=False))
                if event == "end":
                    break
    kinds = [e for e, _ in seen]
    assert kinds[0] == "history" and "event" in kinds and kinds[-1] == "end"
    states = [d["state"] for e, d in seen if e == "status"]
    assert states[0] == "Execute" and states[-1] == "Held"
    assert seen[-1][1] == {"state": "Held"}


@pytest.mark.parametrize("text, bind", [("127.0.0.1:0", ("127.0.0.1", 0)),
                                        ("0.0.0.0:8080", ("0.0.0.0", 8080)),
                                        ("[::1]:9", ("::1", 9))])
def test_bind_addresses(text, bind):
    assert parse_bind(text) == bind


@pytest.mark.parametrize("text", ["8080", "host:", "a:b", "1.2.3.4:70000"])
def test_bad_bind_addresses_are_one_line(text):
    with pytest.raises(LayupError, match="--console"):
        parse_bind(text)


def test_loopback_names():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert is_loopback("127.0.0.2")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3") and not is_loopback("::")
