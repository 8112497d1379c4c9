"""Find device drivers by name through the ``layup.drivers`` entry points, imported lazily.

A driver package registers ``"family.kind" = "module:Class"``; nothing is imported until a
driver is asked for, so a cell without PyBullet can still load its CAN drivers.
"""

from __future__ import annotations

import difflib
from importlib.metadata import EntryPoint, entry_points

from cell.hal.device import Device
from cell.hal.errors import DriverNotFound, DriverNotInstalled

GROUP = "layup.drivers"

#: Driver families this project ships. A name in one of them that is not registered means the
#: package providing it is not installed (or not yet written), not a typo.
PROJECT_FAMILIES = {
    "can": "drivers/can: pip install -e .",
    "canopen": "drivers/canopen: pip install -e .",
    "pybullet": "drivers/pybullet: pip install -e .",
}


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def available() -> list[str]:
    """Names of every registered driver, sorted."""
    return sorted(_entry_points())


def load(name: str) -> type[Device]:
    """Import and return the driver class registered as ``name``.

    Raises:
        DriverNotInstalled: ``name`` belongs to a project family but is not installed, or its
            module cannot be imported (a missing optional dependency).
        DriverNotFound: No driver of that name is known; the message lists the known ones.
    """
    eps = _entry_points()
    known = ", ".join(sorted(eps)) or "(none)"
    ep = eps.get(name)
    if ep is None:
        close = difflib.get_close_matches(name, eps, n=1, cutoff=0.8)
        family = name.split(".", 1)[0]
        if family in PROJECT_FAMILIES and not close:
            raise DriverNotInstalled(
                f"driver {name!r} is not installed (it comes with {PROJECT_FAMILIES[family]}); "
                f"installed drivers: {known}"
            )
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise DriverNotFound(f"unknown driver {name!r}; {hint}known drivers: {known}")
    try:
        obj = ep.load()
    except ImportError as exc:
        raise DriverNotInstalled(
            f"driver {name!r} is registered ({ep.value}) but cannot be imported: {exc}; "
            "install the package or extra that provides it"
        ) from exc
    if not (isinstance(obj, type) and issubclass(obj, Device)):
        raise DriverNotFound(
            f"driver {name!r} ({ep.value}) is not a HAL device class; its package is broken"
        )
    return obj
