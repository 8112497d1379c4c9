"""The operator console of a running ``layup run``: the API and ``layup ctl`` on real runs.

Each run is the small plan (``conftest.small_plan``), attended (it waits for a person in its
wait states), in a process of its own, ended by an emergency stop and ``release``.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import httpx
import pytest
from console_run import ConsoleRun

from cell.cli import main

SLIP = "grasp_slip@1+8:robot=grasp1"


def ctl(capsys, *argv):
    code = main(["ctl", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def states(run) -> list[str]:
    return [r["state"] for r in run.journal() if r.get("what") == "state"]


@pytest.fixture(scope="module")
def run(small_plan, tmp_path_factory):
    r = ConsoleRun(small_plan, tmp_path_factory.mktemp("console") / "run")
    try:
        yield r
    finally:
        r.end()


@pytest.mark.slow
def test_hold_held_unhold_and_refusals_that_change_nothing(run):
    run.wait_for(lambda s: s["state"] == "Execute", what="Execute")
    r = run.command("hold", wait=5)
    assert r.status_code == 202 and r.json()["state"] == "Held", r.text
    before = states(run)
    r = run.command("start")
    assert r.status_code == 409
    assert r.json()["error"] == "Start is not allowed in Held (allowed there: Unhold, Stop, Abort)"
    for name, args, words in [("shift", {"robot": "grasp1", "dx_m": "five"}, "finite number"),
                              ("heater", {"setpoint_c": 300}, "outside the heater's"),
                              ("jump", {}, "unknown command 'jump'")]:
        r = run.command(name, args)
        assert r.status_code == 422 and words in r.json()["error"], r.text
    r = httpx.post(run.url + "/api/command", content=b"hold", timeout=5,
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 400
    time.sleep(0.5)
    s = run.status()
    assert s["state"] == "Held" and s["heater"]["setpoint_c"] != 300
    assert states(run) == before
    assert not [x for x in run.journal() if x.get("what") == "refused"]
    r = run.command("unhold", wait=5)
    assert r.status_code == 202 and r.json()["state"] == "Execute", r.text
    assert states(run)[len(before):] == ["Unholding", "Execute"]
    # Held again, so that the run cannot reach Complete before the next test commands it.
    assert run.command("hold", wait=5).json()["state"] == "Held"


@pytest.mark.slow
def test_layup_ctl_status_commands_refusals_and_watch(run, capsys):
    run.wait_for(lambda s: s["state"] == "Held", what="Held")
    watch = subprocess.Popen([sys.executable, "-m", "cell.cli", "ctl", str(run.run_dir),
                              "watch"], stdout=subprocess.PIPE, text=True)  # fmt: skip
    first = watch.stdout.readline()  # connected: it printed the state
    try:
        assert " Held " in first, first
        code, out, _ = ctl(capsys, run.run_dir, "status")
        assert code == 0 and out.startswith("state Held") and "drape_robot" in out
        code, out, _ = ctl(capsys, run.run_dir, "status", "--json")
        assert code == 0 and json.loads(out)["state"] == "Held"
        code, out, _ = ctl(capsys, run.run_dir, "unhold")
        assert (code, out) == (0, "unhold: accepted; state Execute\n")
        code, out, _ = ctl(capsys, run.run_dir, "hold")
        assert (code, out) == (0, "hold: accepted; state Held\n")
        code, _, err = ctl(capsys, run.run_dir, "start")
        assert code == 2
        assert err == ("layup ctl: refused: Start is not allowed in Held (allowed there: "
                       "Unhold, Stop, Abort) (HTTP 409)\n")
        code, _, err = ctl(capsys, run.run_dir, "shift", "grasp1", 5, 0, -2)
        assert code == 2 and "needs an open intervention" in err
        code, _, err = ctl(capsys, run.run_dir, "shift", "grasp3", 5, 0, -2)
        assert code == 2 and "grasp1 or grasp2" in err and "HTTP 422" in err
        code, _, err = ctl(capsys, run.run_dir, "heater", "warm")
        assert code == 2 and err.count("\n") == 1 and "usage" in err
        code, _, err = ctl(capsys, run.run_dir, "shift", "grasp1")
        assert code == 2 and "shift takes 4 argument(s)" in err
        assert ctl(capsys, run.run_dir, "heater", 44)[0] == 0
        run.wait_for(lambda s: s["heater"]["setpoint_c"] == 44.0, 10, "set-point 44")
        code, out, _ = ctl(capsys, run.run_dir, "estop")
        assert (code, out) == (0, "estop: accepted; state Aborted\n")
        assert ctl(capsys, run.run_dir, "release")[0] == 0
        assert run.proc.wait(timeout=30) == 0
        text, _ = watch.communicate(timeout=30)
        text = first + text
    finally:
        watch.kill()
    lines = text.splitlines()
    moves = [m.groups() for line in lines if (m := re.search(r"state (\w+) -> (\w+)", line))]
    assert moves[-6:] == [("Held", "Unholding"), ("Unholding", "Execute"),
                          ("Execute", "Holding"), ("Holding", "Held"), ("Held", "Aborting"),
                          ("Aborting", "Aborted")], text
    shown = [m.group(1) for line in lines if (m := re.match(r"\s*[\d.]+ s\s+(\w+)", line))]
    assert shown[0] == "Held" and "Execute" in shown and shown[-1] == "Aborted", text
    assert any("estop" in line for line in lines), text
    assert lines[-1] == "run ended in Aborted"
    info = json.loads((run.run_dir / "console.json").read_text())
    assert info["live"] is False and info["state"] == "Aborted" and "token" not in info
    code, _, err = ctl(capsys, run.run_dir, "status")
    assert code == 2 and "has ended (in Aborted)" in err


@pytest.mark.slow
def test_an_intervention_is_shown_shifted_and_acknowledged(small_plan, tmp_path, capsys):
    run = ConsoleRun(small_plan, tmp_path / "slip", "--faults", SLIP)
    try:
        s = run.wait_for(lambda s: s["intervention"] is not None and s["state"] == "Held", 90,
                         "Held for an intervention")  # fmt: skip
        iv = s["intervention"]
        assert iv["kind"] == "slip" and iv["role"] == "grasp1" and iv["evidence_url"] is None
        # A depth picture is taken on the manager's thread once someone asks for one.
        httpx.get(run.url + "/api/depth.png", timeout=5)
        end = time.monotonic() + 10
        while (r := httpx.get(run.url + "/api/depth.png", timeout=5)).status_code != 200:
            assert time.monotonic() < end, r.text
            time.sleep(0.2)
        assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert httpx.get(run.url + "/api/layout.png", timeout=5).status_code == 200
        code, _, err = ctl(capsys, run.run_dir, "unhold")
        assert code == 2 and "acknowledged first" in err
        code, out, _ = ctl(capsys, run.run_dir, "shift", "grasp1", 5, 0, -2)
        assert code == 0, out
        code, out, _ = ctl(capsys, run.run_dir, "acknowledge")
        assert (code, out) == (0, "acknowledge: accepted; state Held\n")
        assert run.status()["intervention"] is None
        rec = run.journal()
        shift = next(r for r in rec if r.get("what") == "shift")
        assert shift["intervention"] == iv["id"] and shift["robot"] == "grasp1"
        assert (shift["dx_m"], shift["dy_m"], shift["dz_m"]) == pytest.approx((0.005, 0, -0.002))
        assert any(r.get("what") == "acknowledged" and r["intervention"] == iv["id"] for r in rec)
    finally:
        assert run.end() == 0
    summary = json.loads((run.run_dir / "summary.json").read_text())
    assert summary["state"] == "Aborted"
    assert summary["interventions"][0]["acknowledged_s"] is not None
    assert summary["interventions"][0]["shifts"] == [{"robot": "grasp1", "dx_m": 0.005,
                                                      "dy_m": 0.0, "dz_m": -0.002}]
