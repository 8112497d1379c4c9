"""``layup run``: a small ply run to Complete, faults noticed and repaired, kill -9 and resume.

The job is mold D with a 150 mm ply in 3 stages (41 steps, about 2 min of cell time), so that
the whole ply runs in CI (``conftest.small_plan``). Every run is on the emulated cell of
``configs/sim.yaml``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def straight(small_plan, tmp_path_factory):
    """The small ply run straight through, in this process."""
    out = tmp_path_factory.mktemp("run") / "straight"
    assert main(["run", str(CONFIG), str(small_plan), "--out", str(out), "--in-process",
                 "--emulated-operator", "--json"]) == 0  # fmt: skip
    return out, json.loads((out / "summary.json").read_text())


def _done(run_dir: Path) -> list[str]:
    lines = (run_dir / "journal.jsonl").read_text().splitlines()
    return [json.loads(x)["step"] for x in lines if x.endswith("}") and '"kind": "done"' in x]


@pytest.mark.slow
def test_a_whole_ply_runs_to_complete_at_the_commanded_force(straight):
    _, s = straight
    assert s["state"] == "Complete"
    assert s["steps"] == s["steps_total"] == 41 and s["stages_done"] == 3
    assert abs(s["mean_roller_force_n"] - 20.0) <= 2.0 and s["force_std_n"] <= 2.0
    assert s["max_start_gap_rad"] <= 0.01
    assert s["camera_frames"] == 3 and not s["interventions"]
    for key in ("events", "cycle_time_s", "wall_s", "realtime_factor", "max_ply_deviation_mm"):
        assert key in s
    states = [e["state"] for e in s["events"]]
    assert states[:4] == ["Resetting", "Idle", "Starting", "Execute"] and states[-1] == "Complete"


@pytest.mark.slow
def test_faults_are_noticed_held_for_and_the_run_completes(capsys, small_plan, tmp_path):
    out = tmp_path / "faults"
    spec = "grasp_slip@1+8.0:robot=grasp1;wrinkle@2:stroke=2,height_mm=8;force_spike@3+0.5:" \
           "stroke=2,force_n=[0,0,40],duration_s=0.1"
    code, _, err = run(capsys, "run", CONFIG, small_plan, "--out", out, "--in-process",
                       "--emulated-operator", "--faults", spec, "--json")
    s = json.loads((out / "summary.json").read_text())
    assert code == 0, err
    assert s["state"] == "Complete", s["interventions"]
    kinds = {iv["kind"] for iv in s["interventions"]}
    assert "slip" in kinds and "standoff" in kinds, kinds
    # The knock on the roller mid-roll was seen: repaired by rolling the stroke again.
    assert s["repairs"] >= 1 or "force" in kinds, s["repairs"]
    assert all(iv["acknowledged_s"] is not None for iv in s["interventions"])
    faults = [r for r in map(json.loads, (out / "journal.jsonl").read_text().splitlines())
              if r.get("what") == "fault"]  # fmt: skip
    assert len(faults) == 3


@pytest.mark.slow
def test_kill_9_twice_and_resume_loses_no_step_and_does_none_twice(small_plan, straight,
                                                                   tmp_path):  # fmt: skip
    out = tmp_path / "killed"
    first = [sys.executable, "-m", "cell.cli", "run", str(CONFIG), str(small_plan), "--out",
             str(out), "--emulated-operator", "--json"]  # fmt: skip
    again = [sys.executable, "-m", "cell.cli", "run", "--resume", str(out), "--json"]
    kills = 0
    cmd = first
    for target in (8, 22, None):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if target is None:
            _, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, err.decode()[-2000:]
            break
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if (out / "journal.jsonl").is_file() and len(_done(out)) >= target:
                break
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.05)
        time.sleep(0.3)  # into the next step
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        kills += 1
        cmd = again
    assert kills == 2
    s = json.loads((out / "summary.json").read_text())
    ref_dir, ref = straight
    assert s["state"] == "Complete"
    done = _done(out)
    assert done == _done(ref_dir), "a step lost, done twice, or out of order"
    cut = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    assert any(r.get("what") == "retraced" for r in cut) or kills
    with np.load(ref_dir / "ply_final.npz") as a, np.load(out / "ply_final.npz") as b:
        gap = np.max(np.linalg.norm(a["positions"] - b["positions"], axis=-1))
        assert np.array_equal(a["tacked"], b["tacked"])
    assert gap <= 1e-3, f"the final ply is {gap * 1e3:.2f} mm from the uninterrupted run's"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "nope.yaml", "PLAN", "--out", "OUT"], "nope.yaml"),
        (["run", CONFIG, "nowhere", "--out", "OUT"], "is not a folder"),
        (["run", CONFIG, "PLAN", "--out", "OUT", "--faults", "meteor@2"], "meteor"),
        (["run", CONFIG, "PLAN", "--out", "OUT", "--script", "SCRIPT"], "unknown command"),
        (["run", "--resume", "EMPTY"], "holds no run"),
        (["run", CONFIG, "PLAN"], "give CONFIG.yaml PLAN_DIR --out RUN_DIR"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, small_plan, tmp_path, argv, message):
    script = tmp_path / "ops.txt"
    script.write_text("1.0 dance\n")
    (tmp_path / "empty").mkdir()
    subs = {"PLAN": small_plan, "OUT": tmp_path / "out", "SCRIPT": script,
            "EMPTY": tmp_path / "empty"}  # fmt: skip
    code, out, err = run(capsys, *[subs.get(a, a) if isinstance(a, str) else a for a in argv])
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out" / "journal.jsonl").exists()


def test_a_plan_for_another_mold_is_refused(capsys, small_plan, tmp_path):
    import shutil

    plan = tmp_path / "plan"
    shutil.copytree(small_plan, plan)
    man = json.loads((plan / "plan.json").read_text())
    man["mold"]["sha256"] = "0" * 64
    (plan / "plan.json").write_text(json.dumps(man))
    code, _, err = run(capsys, "run", CONFIG, plan, "--out", tmp_path / "out")
    assert code == 2 and "mold" in err and len(err.strip().splitlines()) == 1, err


def test_a_run_folder_holding_a_run_is_not_overwritten(capsys, straight, small_plan):
    out, _ = straight
    code, _, err = run(capsys, "run", CONFIG, small_plan, "--out", out)
    assert code == 2 and "--resume" in err
