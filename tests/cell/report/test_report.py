"""The run report on run folders made here: refusals, older runs, the time table's sums."""

from __future__ import annotations

import base64
import json
import re

import pytest

from cell.cli import main
from cell.report.build import SECTIONS, build_report
from cell.report.run_folder import ReportError, read_run_folder
from cell.report.times import record_times, time_table

PNG = b"\x89PNG\r\n\x1a\n"


def _states(*marks):
    return [{"what": "state", "state": s, "from": "", "cause": "", "t_s": t} for t, s in marks]


def _write_run(d, records, summary=None):
    d.mkdir(parents=True, exist_ok=True)
    (d / "run.json").write_text(json.dumps({"config": "c.yaml", "plan": str(d / "nope"),
                                            "faults": None, "seed": 0}))  # fmt: skip
    lines = []
    for i, r in enumerate(records):
        kind = r.pop("kind", "event")
        lines.append(json.dumps({"seq": i, "kind": kind, "wall_s": 1000.0 + i, **r}))
    (d / "journal.jsonl").write_text("\n".join(lines) + "\n")
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    return d


def _older_run(tmp_path):
    """A run of an older layup: a journal and a summary, no telemetry, frames or bundle."""
    recs = _states((0.0, "Resetting"), (0.0, "Idle"), (0.0, "Starting"))
    recs.append({"what": "started", "clock_s": 5.0})
    recs += _states((0.0, "Execute"), (0.0, "Suspending"), (0.0, "Suspended"),
                    (4.0, "Unsuspending"), (4.0, "Execute"))  # fmt: skip
    recs += [{"kind": "intent", "step": "s01-grasp", "stage": 1, "step_kind": "grasp"},
             {"kind": "motion", "step": "s01-grasp", "role": "grasp1", "index": 0, "t_s": 4.0},
             {"kind": "done", "step": "s01-grasp", "t_s": 7.0},
             {"what": "intervention", "intervention": {
                 "id": 1, "stage": 1, "step": "s01-stroke000", "kind": "slip", "message": "m",
                 "evidence": None, "t_s": 9.0, "role": "grasp1", "acknowledged_s": None,
                 "shifts": []}}]  # fmt: skip
    recs += _states((9.0, "Holding"), (9.5, "Held"))
    # The operator's shift and acknowledgement come just before the unhold, by the wall.
    n = len(recs)
    recs += [{"what": "shift", "intervention": 1, "dx_mm": 2.0, "wall_s": 1000.0 + n + 1.9},
             {"what": "acknowledged", "intervention": 1, "wall_s": 1000.0 + n + 1.95}]
    recs += _states((30.0, "Unholding"), (30.5, "Execute"), (50.0, "Completing"))
    recs.append({"what": "completed", "clock_s": 55.0})
    recs += _states((50.0, "Complete"))
    return _write_run(tmp_path / "old", recs, {"state": "Complete", "cycle_time_s": 50.0,
                                               "strokes": {"s01-stroke000": {
                                                   "mean_n": 20, "std_n": 1, "min_n": 18,
                                                   "max_n": 22, "samples": 9}}})  # fmt: skip


def test_an_older_run_is_reported_with_what_is_missing(tmp_path):
    folder = read_run_folder(_older_run(tmp_path))
    page, facts = build_report(folder)
    for key in SECTIONS:
        assert f"id='{key.replace(' ', '-')}'" in page, key
    assert "no telemetry.jsonl" in page and "no video" in page.lower()
    assert "not there" in page  # the bundle
    assert not re.search(r"https?://", page)
    for src in re.findall(r'<img[^>]*src="([^"]+)"', page):
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(PNG)
    t = facts["time_table_s"]
    # 4 s suspended, 21 s held (9 to 30.5), the rest of the 50 s executing.
    assert t["waiting"] == pytest.approx(4.0) and t["intervention"] == pytest.approx(21.5)
    assert t["layup"] + t["waiting"] + t["intervention"] == pytest.approx(50.0)
    assert re.search(r"acknowledged 2\d\.\d s after it was raised; the cell went on "
                     r"\(Execute\) 21\.5 s after", page), page
    assert "dx_mm=2.0" in page


def test_invocations_of_a_resumed_run_are_joined_end_to_start():
    recs = _states((0.0, "Starting"), (0.0, "Execute"), (10.0, "Aborting"), (10.5, "Aborted"),
                   (0.0, "Resetting"), (0.2, "Execute"), (8.0, "Complete"))  # fmt: skip
    recs.insert(1, {"what": "started"})
    for i, r in enumerate(recs):
        r.update(seq=i, kind="event", wall_s=float(i))
    t = record_times(recs)
    assert list(t) == pytest.approx([0, 0, 0, 10, 10.5, 10.5, 10.7, 18.5])
    table = time_table(recs, t)
    assert sum(table.values()) == pytest.approx(18.5)
    assert table["other"] == pytest.approx(0.7)


def test_refusals_are_one_line_and_exit_2(tmp_path, capsys):
    cases = {"missing": tmp_path / "nothing-here", "plain": tmp_path / "empty"}
    cases["plain"].mkdir()
    good = _older_run(tmp_path)
    torn = tmp_path / "torn"
    torn.mkdir()
    for f in good.iterdir():
        (torn / f.name).write_bytes(f.read_bytes())
    (torn / "journal.jsonl").write_bytes((good / "journal.jsonl").read_bytes()[:-30])
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    for f in good.iterdir():
        (damaged / f.name).write_bytes(f.read_bytes())
    lines = (good / "journal.jsonl").read_text().splitlines()
    lines[3] = lines[3][:20]
    (damaged / "journal.jsonl").write_text("\n".join(lines) + "\n")
    for name, path in [*cases.items(), ("torn", torn), ("damaged", damaged)]:
        assert main(["report", str(path)]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err and "Traceback" not in err, (name, err)
        assert not (path / "report.html").exists()
    with pytest.raises(ReportError, match="its last line is torn"):
        read_run_folder(torn)
    with pytest.raises(ReportError, match="line 4 is not JSON"):
        read_run_folder(damaged)
    assert main(["report", str(good), "--out", str(tmp_path / "r.html")]) == 0
    assert (tmp_path / "r.html").stat().st_size > 1000
