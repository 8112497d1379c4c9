"""Shared pieces of the subcommands: job selection, all-or-nothing output folders, progress."""

from __future__ import annotations

import argparse
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from plans.errors import LayupError
from plans.job import Job, builtin_job, load_job


def add_job_arguments(p: argparse.ArgumentParser) -> None:
    """``JOB.yaml`` or ``--mold NAME``: what to plan."""
    p.add_argument("job", nargs="?", metavar="JOB.yaml", help="job file")
    p.add_argument("--mold", metavar="NAME", help="use the default job of a built-in mold")


def job_from_args(args: argparse.Namespace) -> Job:
    """Return the job the user named, or raise a one-line error."""
    if (args.job is None) == (args.mold is None):
        raise LayupError("give a job file or --mold NAME (one of them); see --help")
    return builtin_job(args.mold) if args.mold else load_job(args.job)


@contextmanager
def staged_output(out: str | Path) -> Iterator[Path]:
    """Yield a scratch folder whose files land in ``out`` only if the block succeeds.

    An error inside the block leaves ``out`` as it was (not created if it did not exist), so
    a failed run never leaves a half-written result behind.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise LayupError(f"--out '{out}' exists and is not a folder; choose another path")
    tmp = Path(tempfile.mkdtemp(prefix="layup-"))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        out.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.iterdir()):
            dest = out / f.name
            if dest.is_dir() and not dest.is_symlink():
                shutil.rmtree(dest)
            shutil.move(str(f), str(dest))
    except OSError as exc:
        raise LayupError(f"cannot write to --out '{out}': {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def stage_progress() -> Iterator[Callable[[str, float], None]]:
    """Yield ``report(stage, fraction)`` drawing one progress bar per stage on stderr.

    On stderr, so that ``--json`` output on stdout stays clean; the bars vanish when done.
    """
    from rich.console import Console
    from rich.progress import Progress

    with Progress(console=Console(stderr=True), transient=True) as bar:
        tasks: dict[str, int] = {}

        def report(stage: str, frac: float) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=1.0)
            bar.update(tasks[stage], completed=frac)

        yield report
