"""The operator console's page in a real headless browser (Debian's Chromium via Playwright):
it shows the state as it changes, Hold leads to Held, an intervention is acknowledged.

Targets (issue 19): the page reflects a state change within 0.5 s; a command's round trip
(click to the new state shown) within 1 s. The run binds a non-loopback address, so the page
works through its token too.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
import pytest
from console_run import ConsoleRun

CHROMIUM = "/usr/bin/chromium"
SHOWN_S = 0.5
ROUND_TRIP_S = 1.0

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).is_file() and shutil.which("chromium") is None,
    reason="Debian's chromium is not installed (tools/bootstrap.sh installs it)",
)


@pytest.mark.slow
def test_the_page_follows_the_run_holds_and_acknowledges(small_plan, tmp_path):
    from playwright.sync_api import sync_playwright

    # The drape robot goes silent mid-roll: the run holds with an intervention and, attended,
    # waits there for the page however slow the machine is. Acknowledged, it goes on, and the
    # page holds it again.
    run = ConsoleRun(small_plan, tmp_path / "page", "--console", "0.0.0.0:0", "--faults",
                     "device_timeout@1+9:device=drape,duration_s=2")  # fmt: skip
    try:
        assert run.token
        assert httpx.get(run.url + "/", timeout=5).status_code == 401
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM,
                                        args=["--no-sandbox", "--disable-gpu"])  # fmt: skip
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            failed = []
            page.on("requestfailed", lambda r: failed.append(r.url))
            # Refused commands answer 409 on purpose; anything else failing is a missing asset.
            page.on(
                "response",
                lambda r: (
                    failed.append(r.url)
                    if r.status >= 400 and not r.url.endswith("/api/command")
                    else None
                ),
            )
            page.goto(f"{run.url}/?token={run.token}")
            page.wait_for_function("document.getElementById('link').textContent === 'live'")

            # The intervention: Held, with its panel, evidence and controls.
            page.wait_for_selector("#intervention:not([hidden])", timeout=90_000)
            page.wait_for_function("document.getElementById('state').textContent === 'Held'")
            assert "drape_robot" in page.locator("#iv-message").inner_text()
            page.get_by_role("button", name="Unhold").click()  # refused, the page says why
            page.wait_for_function("document.getElementById('message').textContent"
                                   ".includes('acknowledged first')")  # fmt: skip
            # Pictures: the depth image and the cell layout loaded; nothing failed to load.
            page.wait_for_function("document.getElementById('depth').naturalWidth > 0",
                                   timeout=15_000)  # fmt: skip
            page.wait_for_function("document.getElementById('layout').naturalWidth > 0")
            shot = tmp_path / "console.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 20_000  # not blank
            if os.environ.get("LAYUP_CONSOLE_SCREENSHOT"):  # how docs/console.png is made
                shutil.copy(shot, os.environ["LAYUP_CONSOLE_SCREENSHOT"])
            page.select_option("#shift-robot", "grasp1")
            page.fill("#shift-dx", "5")
            page.fill("#shift-dz", "-2")
            page.get_by_role("button", name="Shift").click()
            page.wait_for_function("document.getElementById('message').textContent"
                                   " === 'shift: accepted'")  # fmt: skip
            page.get_by_role("button", name="Acknowledge").click()
            page.wait_for_selector("#intervention", state="hidden", timeout=5_000)
            assert run.status()["intervention"] is None
            done = run.status()["steps_done"]

            # Unhold: on again (Unholding brings the devices up first, which takes its time);
            # the cut stroke is retraced and rolled again, then the run goes on.
            page.get_by_role("button", name="Unhold", exact=True).click()
            page.wait_for_function("document.getElementById('state').textContent === 'Execute'",
                                   timeout=15_000)  # fmt: skip
            run.wait_for(lambda s: s["steps_done"] > done, 60, "the cut stroke done again")
            # Hold: click to Held shown.
            t0 = time.monotonic()
            page.get_by_role("button", name="Hold", exact=True).click()
            page.wait_for_function("document.getElementById('state').textContent === 'Held'",
                                   timeout=10_000)  # fmt: skip
            round_trip_s = time.monotonic() - t0
            assert run.status()["state"] == "Held"

            shown = page.evaluate("window.layupShown")
            browser.close()
        assert not failed, failed
    finally:
        run.end()
    lags = [s["shownMs"] / 1e3 - s["changedS"] for s in shown[1:] if s["changedS"]]
    print(
        f"state changes shown {len(lags)}, latency max {max(lags):.3f} s, "
        f"round trip {round_trip_s:.3f} s"
    )
    assert len(lags) >= 3
    assert max(lags) <= SHOWN_S, lags
    assert round_trip_s <= ROUND_TRIP_S
