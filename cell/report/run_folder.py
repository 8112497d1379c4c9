"""A run folder read for its report: every file ``layup run`` writes, checked, nothing changed.

What a run folder lacks (telemetry, frames or a summary of an older or cut run) is listed in
``notes``; what makes it no run folder, or a damaged journal, is refused with one line.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.report.recorder import FRAMES_DIR, TELEMETRY_FILE
from plans.errors import LayupError

RUN_FILE, JOURNAL_FILE, SUMMARY_FILE = "run.json", "journal.jsonl", "summary.json"


class ReportError(LayupError):
    """A folder cannot be reported on: not a run folder, or a damaged file in it."""


@dataclass
class RunFolder:
    """The files of one run folder, as read.

    Attributes:
        path: The folder.
        run: ``run.json`` (what was asked).
        records: The journal's records, oldest first.
        summary: ``summary.json``, or None (a run still going, or cut).
        plan_dir: The bundle the run executed (the registered one if it registered), or None.
        manifest: Its ``plan.json``, or None.
        telemetry: ``telemetry.jsonl`` rows, or None (a run recorded without it).
        frames: ``frames/index.jsonl`` rows (with ``path``), or None.
        notes: What is missing, in words, for the report to say.
    """

    path: Path
    run: dict
    records: list[dict]
    summary: dict | None = None
    plan_dir: Path | None = None
    manifest: dict | None = None
    telemetry: list[dict] | None = None
    frames: list[dict] | None = None
    notes: list[str] = field(default_factory=list)

    def plan_file(self, name: str) -> Path | None:
        """A file of the bundle, if it is there."""
        if self.plan_dir is None or not (self.plan_dir / name).is_file():
            return None
        return self.plan_dir / name


def read_run_folder(path: str | Path) -> RunFolder:
    """Read ``path`` as a run folder.

    Raises:
        ReportError: ``path`` is no run folder (no ``run.json`` or journal), or its
            ``run.json``, journal or summary is not readable JSON, or the journal is torn.
    """
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"{path} is not a folder; give the --out folder of a 'layup run'")
    for name in (RUN_FILE, JOURNAL_FILE):
        if not (path / name).is_file():
            raise ReportError(f"{path} is not a run folder ({name} missing); give the --out "
                              "folder of a 'layup run'")  # fmt: skip
    run = _json_file(path / RUN_FILE)
    if not isinstance(run, dict):
        raise ReportError(f"{path / RUN_FILE}: not a JSON object")
    folder = RunFolder(path, run, read_journal(path / JOURNAL_FILE))
    if (path / SUMMARY_FILE).is_file():
        folder.summary = _json_file(path / SUMMARY_FILE)
    else:
        folder.notes.append("no summary.json: the run is still going or was cut; the figures "
                            "below come from the journal alone")  # fmt: skip
    for candidate in (run.get("plan"), path / "plan"):
        if candidate and (Path(candidate) / "plan.json").is_file():
            folder.plan_dir = Path(candidate)
            folder.manifest = _json_file(folder.plan_dir / "plan.json")
            break
    else:
        folder.notes.append(f"the plan bundle ({run.get('plan')}) is not there: no plan "
                            "pictures, planned timeline or planning times")  # fmt: skip
    tele = path / TELEMETRY_FILE
    if tele.is_file():
        folder.telemetry = _json_lines(tele, strict=False)
    else:
        folder.notes.append(f"no {TELEMETRY_FILE} (run recorded without telemetry): force is "
                            "shown per stroke from the summary, no heater temperature")
    index = path / FRAMES_DIR / "index.jsonl"
    if index.is_file():
        rows = _json_lines(index, strict=False)
        folder.frames = [r | {"path": path / FRAMES_DIR / r["file"]} for r in rows
                         if (path / FRAMES_DIR / str(r.get("file"))).is_file()]  # fmt: skip
    else:
        folder.notes.append("no frames/ (run recorded without pictures of the cell): no video")
    return folder


def read_journal(path: Path) -> list[dict]:
    """The journal's records, read only; a torn or damaged journal is refused."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        raise ReportError(f"{path}: its last line is torn (the run was cut while writing it); "
                          "'layup run --resume' repairs the journal, then report")  # fmt: skip
    records = _json_lines(path, strict=True)
    for i, r in enumerate(records):
        if not isinstance(r, dict) or r.get("seq") != i or "kind" not in r:
            raise ReportError(f"{path}: record {i} is not journal record {i}; the journal "
                              "is damaged")  # fmt: skip
    if not records:
        raise ReportError(f"{path}: the journal is empty; the run never started")
    return records


def _json_file(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: not readable JSON ({exc})") from None


def _json_lines(path: Path, strict: bool) -> list[dict]:
    out = []
    lines = path.read_text(errors="replace").splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except ValueError:
            if strict:
                raise ReportError(f"{path}: line {n} is not JSON; the file is damaged") from None
            if n < len(lines):  # only a recorder's last line may be cut
                raise ReportError(f"{path}: line {n} is not JSON; the file is damaged") from None
    return out


def load_npz(path: Path) -> dict[str, np.ndarray] | None:
    """An NPZ's arrays, or None if the file is not there or not readable."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as d:
            return {k: d[k] for k in d.files}
    except (OSError, ValueError):
        return None
