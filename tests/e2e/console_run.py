"""A ``layup run --attended`` of the small plan in a process of its own, with its console.

Shared by the console's end-to-end tests (API, ``layup ctl``, the headless browser).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import httpx

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"


class ConsoleRun:
    """The run's process, folder and console address."""

    def __init__(self, plan: Path, out: Path, *extra: str) -> None:
        self.run_dir = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.stderr_path = out.parent / f"{out.name}.stderr"
        self.stderr = open(self.stderr_path, "w")
        argv = [sys.executable, "-m", "cell.cli", "run", str(CONFIG), str(plan), "--out",
                str(out), "--in-process", "--no-camera-check", "--no-register", "--attended",
                "--json", *extra]
        self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=self.stderr)
        self.info = self._wait_console(90.0)
        self.url = self.info["url"]
        self.token = self.info.get("token")

    def _wait_console(self, timeout_s: float) -> dict:
        p = self.run_dir / "console.json"
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise AssertionError("the run ended before its console came up: "
                                     + self.stderr_path.read_text())
            if p.is_file():
                info = json.loads(p.read_text())
                if info.get("live"):
                    return info
            time.sleep(0.1)
        raise AssertionError("no console.json within the time")

    @property
    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def status(self) -> dict:
        return httpx.get(self.url + "/api/status", headers=self.headers, timeout=10).json()

    def command(self, name: str, args: dict | None = None, wait: float = 0.0) -> httpx.Response:
        return httpx.post(self.url + "/api/command" + (f"?wait={wait}" if wait else ""),
                          json={"name": name, "args": args or {}}, headers=self.headers,
                          timeout=10 + wait)

    def wait_for(self, pred, timeout_s: float = 60.0, what: str = "") -> dict:
        end = time.monotonic() + timeout_s
        s = self.status()
        while time.monotonic() < end:
            s = self.status()
            if pred(s):
                return s
            time.sleep(0.05)
        raise AssertionError(f"not reached within {timeout_s} s: {what}; last {s.get('state')}")

    def journal(self) -> list[dict]:
        lines = (self.run_dir / "journal.jsonl").read_text().splitlines()
        return [json.loads(x) for x in lines if x.endswith("}")]

    def end(self) -> int:
        """Emergency-stop, release and wait for the process; kill it if it hangs."""
        try:
            if self.proc.poll() is None:
                self.command("estop", wait=5)
                self.command("release")
            return self.proc.wait(timeout=30)
        except Exception:
            self.proc.kill()
            self.proc.wait()
            raise
        finally:
            self.stderr.close()
