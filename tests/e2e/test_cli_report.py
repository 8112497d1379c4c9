"""``layup report`` on a short real run: one wrinkle held for, telemetry and frames recorded."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import pytest

from cell.cli import main
from cell.report.build import SECTIONS

CONFIG = str(Path(__file__).resolve().parents[2] / "configs" / "sim.yaml")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def reported(small_plan, tmp_path_factory):
    """A run with one wrinkle (an intervention with its picture), and its report."""
    out = tmp_path_factory.mktemp("report") / "run"
    assert main(["run", CONFIG, str(small_plan), "--out", str(out), "--in-process", "--video",
                 "--emulated-operator", "--faults", "wrinkle@2:stroke=2,height_mm=8"]) == 0
    assert main(["report", str(out)]) == 0
    return out, (out / "report.html").read_text()


@pytest.mark.slow
def test_the_report_has_every_section_and_every_picture_inlined(reported):
    out, page = reported
    for key in SECTIONS:
        assert f"id='{key.replace(' ', '-')}'" in page, key
    assert not re.search(r"https?://", page)
    srcs = re.findall(r'<img[^>]*src="([^"]+)"', page)
    assert len(srcs) >= 6 + 4  # the plan's pictures, the run's figures, the evidence
    for src in srcs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(PNG)
    assert "Intervention 1" in page and "evidence of intervention 1" in page
    assert "From telemetry.jsonl" in page
    video = re.search(r"<video[^>]*src='data:video/mp4;base64,([^']+)'", page)
    assert video and base64.b64decode(video.group(1))[4:8] == b"ftyp"
    assert (out / "run.mp4").stat().st_size > 10_000


@pytest.mark.slow
def test_the_time_table_adds_up_to_the_cycle_time(reported, capsys):
    out, _ = reported
    assert main(["report", str(out), "--no-video", "--json", "--out",
                 str(out / "again.html")]) == 0
    facts = json.loads(capsys.readouterr().out)
    s = json.loads((out / "summary.json").read_text())
    t = facts["time_table_s"]
    assert t["intervention"] > 19.0  # the emulated operator's 20 s at the cell
    assert t["layup"] + t["waiting"] + t["intervention"] + t.get("other", 0.0) == \
        pytest.approx(s["cycle_time_s"], abs=0.05)
    assert t["total"] == pytest.approx(t["cell"] + t["planning"] + t["registration"])
    assert facts["interventions"] == len(s["interventions"]) == 1


@pytest.mark.slow
def test_the_report_opens_offline_in_a_browser(reported, tmp_path):
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    if not shutil.os.path.exists(chromium):
        pytest.skip("no Chromium at /usr/bin/chromium (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="Playwright is not installed (pip install playwright)")
    out, _ = reported
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.route("**/*", lambda route: route.continue_() if route.request.url.startswith(
            ("file:", "data:")) else route.abort())
        page.goto((out / "report.html").as_uri())
        page.wait_for_load_state("load")
        broken = page.evaluate("[...document.images].filter(i => !i.complete || "
                               "i.naturalWidth === 0).length")
        total = page.evaluate("document.images.length")
        shot = tmp_path / "report.png"
        page.screenshot(path=str(shot), full_page=False)
        browser.close()
    assert total >= 10 and broken == 0
    from PIL import Image

    im = Image.open(shot).convert("L")
    lo, hi = im.getextrema()
    assert hi - lo > 100  # not blank
