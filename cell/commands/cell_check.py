"""``layup cell check CONFIG.yaml [--json]``: connect, activate and self-test every device.

A diagnostic: it reports each device's result and moves nothing. Bad configuration is an
error (exit 2); a device that fails its check is a row with ok = false, and then exit 2 too.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

from rich.console import Console
from rich.table import Table

from cell.config import ConfigError, DriverUnavailable, build_device, load_config
from cell.hal.device import Device
from cell.hal.errors import HalError
from plans.errors import LayupError

log = logging.getLogger(__name__)


class CellCheckFailed(LayupError):
    """At least one device did not pass its check."""


@dataclass(frozen=True)
class DeviceReport:
    """The outcome of checking one device."""

    name: str
    kind: str
    driver: str
    ok: bool
    detail: str


def check_device(device: Device) -> str:
    """Configure, activate and self-test ``device``, then close it; return the self-test line."""
    start = time.monotonic()
    try:
        with device:
            summary = device.self_test()
    finally:
        device.close()
    return f"{summary} ({time.monotonic() - start:.2f} s)"


def check_cell(path: str, *, progress: bool = False) -> list[DeviceReport]:
    """Check every device of the configuration at ``path``.

    Args:
        path: The cell configuration file.
        progress: Show which device is being checked on stderr (connecting can take seconds).

    Raises:
        ConfigError: The configuration is invalid (before any device is contacted).
    """
    config = load_config(path)
    built: list[tuple[Any, Device | None, str]] = []
    try:
        for spec in config.devices.values():
            try:
                built.append((spec, build_device(spec, source=config.source), ""))
            except DriverUnavailable as exc:
                built.append((spec, None, str(exc.__cause__ or exc)))
    except ConfigError:
        for _, device, _ in built:
            if device is not None:
                device.close()
        raise
    reports = []
    console = Console(stderr=True)
    for spec, device, why in built:
        if device is None:
            reports.append(DeviceReport(spec.name, spec.kind, spec.driver, False, why))
            continue
        try:
            if progress:
                with console.status(f"checking {spec.name} ({spec.driver})"):
                    detail = check_device(device)
            else:
                detail = check_device(device)
            ok = True
        except HalError as exc:
            detail, ok = f"{type(exc).__name__}: {exc}", False
        except Exception as exc:  # a driver bug must not hide the other devices' results
            log.debug("check of %s failed", spec.name, exc_info=True)
            detail, ok = f"driver error: {type(exc).__name__}: {exc}", False
        reports.append(DeviceReport(spec.name, spec.kind, spec.driver, ok, detail))
    return reports


def _print_table(path: str, reports: list[DeviceReport]) -> None:
    table = Table(title=f"cell check: {path}")
    for col in ("device", "kind", "driver", "ok", "detail"):
        table.add_column(col, overflow="fold")
    for r in reports:
        ok = "[green]ok[/green]" if r.ok else "[red]FAIL[/red]"
        table.add_row(r.name, r.kind, r.driver, ok, r.detail)
    Console().print(table)


def run(args: argparse.Namespace) -> int:
    """Handle ``layup cell check``."""
    reports = check_cell(args.config, progress=not args.json and sys.stderr.isatty())
    if args.json:
        print(json.dumps({"devices": [asdict(r) for r in reports]}, indent=2))
    else:
        _print_table(args.config, reports)
    failed = [r.name for r in reports if not r.ok]
    if failed:
        raise CellCheckFailed(
            f"{len(failed)} of {len(reports)} devices failed: {', '.join(failed)}"
        )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``cell check`` (sharing the ``cell`` group with other cell subcommands)."""
    cell = sub.choices.get("cell")
    if cell is None:
        cell = sub.add_parser("cell", help="work with the cell's devices")
        cell.set_defaults(cell_sub=cell.add_subparsers(dest="cell_command", required=True))
    cell_sub = cell.get_default("cell_sub")
    parser = cell_sub.add_parser(
        "check",
        help="connect, activate and self-test every device of a cell configuration",
        description="Connect to, activate and self-test every device named in CONFIG; print "
        "one row per device. Exits 2 if the configuration is bad or any device fails.",
    )
    parser.add_argument("config", metavar="CONFIG.yaml", help="cell configuration file")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)
