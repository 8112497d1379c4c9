"""The cell configuration: which devices make up the cell, their drivers, limits and poses.

Parses and validates a YAML file into frozen specs (degrees and millimetres end here), and
builds devices from them through the driver registry. It holds no device logic of its own.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cell.hal import registry
from cell.hal.camera import CameraIntrinsics, check_pose
from cell.hal.device import Device
from cell.hal.errors import DriverNotFound, DriverNotInstalled, DriverOptionError
from cell.hal.limits import (
    IIWA14_R820_DATASHEET,
    N_JOINTS,
    GripperLimits,
    HeaterLimits,
    RobotLimits,
)
from plans.errors import LayupError
from plans.robot.se3 import rpy

KINDS = ("robot", "gripper", "heater", "camera")
ROBOT_ROLES = ("draping", "grasping")
#: What a layup cell needs (paper Sec. 4): one draping robot, two grasping robots each with a
#: gripper, a heater and a depth camera.
REQUIRED_ROLES = {"draping": 1, "grasping": 2}

_COMMON_KEYS = ("kind", "driver", "options")
_KIND_KEYS = {
    "robot": ("role", "T_world_robot", "limits"),
    "gripper": ("mounted_on", "limits"),
    "heater": ("limits",),
    "camera": ("T_world_camera", "intrinsics"),
}
_TOP_KEYS = ("version", "name", "robot_limits", "devices", "plan_roles")
#: The robot roles of a plan bundle, and the config role each must have.
PLAN_ROLES = {"drape": "draping", "grasp1": "grasping", "grasp2": "grasping"}
_ROBOT_LIMIT_KEYS = (
    "model",
    "joint_range_deg",
    "max_speed_deg_s",
    "max_torque_nm",
    "workspace_m",
    "stiffness_n_m",
    "max_contact_force_n",
)
_DATASHEETS = {"iiwa14_r820": IIWA14_R820_DATASHEET}


class ConfigError(LayupError):
    """The cell configuration is malformed or names something that does not exist.

    Attributes:
        key: Dotted path of the offending key (``devices.heater.options.channel``).
    """

    def __init__(self, key: str, message: str, *, source: str | None = None) -> None:
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {message}" if key else f"{where}{message}")
        self.key = key


class DriverUnavailable(ConfigError):
    """A device names a driver of a known family that is not installed here."""


@dataclass(frozen=True, eq=False)
class DeviceSpec:
    """One device of the cell, validated.

    Attributes:
        name: Device name (its key under ``devices``).
        kind: ``robot``, ``gripper``, ``heater`` or ``camera``.
        driver: Registered driver name (``can.heater``, ``pybullet.robot``, ...).
        options: Driver options, passed to the driver as keyword arguments.
        role: Robots: ``draping`` or ``grasping``.
        mounted_on: Grippers: the robot carrying it.
        T_world_device: Robots: ``T_world_robot`` (base frame); cameras: ``T_world_camera``
            (optical frame); 4x4.
        limits: Robot, gripper or heater limits.
        intrinsics: Cameras: image intrinsics.
    """

    name: str
    kind: str
    driver: str
    options: Mapping[str, Any] = field(default_factory=dict)
    role: str | None = None
    mounted_on: str | None = None
    T_world_device: np.ndarray | None = None
    limits: RobotLimits | GripperLimits | HeaterLimits | None = None
    intrinsics: CameraIntrinsics | None = None

    def context(self) -> dict[str, Any]:
        """Keyword arguments the cell gives the driver besides its options.

        Each reaches the driver only if its constructor takes a parameter of that name, so an
        emulated gripper can learn which robot carries it while a CAN gripper never sees it.
        """
        ctx: dict[str, Any] = {}
        if self.limits is not None:
            ctx["limits"] = self.limits
        if self.kind == "robot":
            ctx["T_world_robot"] = self.T_world_device
            ctx["role"] = self.role
        if self.kind == "gripper":
            ctx["mounted_on"] = self.mounted_on
        if self.kind == "camera":
            ctx["T_world_camera"] = self.T_world_device
            ctx["intrinsics"] = self.intrinsics
        return ctx


@dataclass(frozen=True, eq=False)
class CellConfig:
    """A validated cell configuration.

    Attributes:
        name: Cell name.
        devices: Device specs by name, in file order.
        source: The file it came from, for messages.
        plan_roles: Which robot plays each role of a plan bundle (``drape``, ``grasp1``,
            ``grasp2``); from ``plan_roles:``, else the draping robot and the grasping robots
            in file order.
    """

    name: str
    devices: Mapping[str, DeviceSpec]
    source: str | None = None
    plan_roles: Mapping[str, str] = field(default_factory=dict)

    def of_kind(self, kind: str) -> list[DeviceSpec]:
        """Specs of every device of ``kind``, in file order."""
        return [d for d in self.devices.values() if d.kind == kind]


# -- loading -----------------------------------------------------------------------------


class UniqueKeyLoader(yaml.SafeLoader):
    """A safe loader that refuses duplicate keys (PyYAML silently keeps the last one)."""


def _construct_mapping(loader: UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node)


UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_config(path: str | Path) -> CellConfig:
    """Read and validate a cell configuration file.

    Driver names are checked only when devices are built, so a file naming drivers that are
    not installed here still loads.

    Raises:
        ConfigError: Naming the key at fault and how to fix it.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(
            "", f"cannot read cell configuration {str(path)!r}: {exc.strerror}"
        ) from None
    return parse_config(text, source=str(path))


def parse_config(text: str, *, source: str | None = None) -> CellConfig:
    """Validate a cell configuration given as YAML text (see :func:`load_config`)."""
    try:
        raw = yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "YAML"
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(where, f"not valid YAML: {problem}", source=source) from None
    return _Parser(source).cell(raw)


class _Parser:
    def __init__(self, source: str | None) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(key, message, source=self.source)

    def mapping(self, key: str, value: Any, allowed: Iterable[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(key or "top level", f"must be a mapping, got {type(value).__name__}")
        allowed = tuple(allowed)
        for k in value:
            if k not in allowed:
                close = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise self.fail(
                    f"{key}.{k}" if key else str(k),
                    f"unknown key; {hint}valid keys here: {', '.join(allowed)}",
                )
        return value

    def numbers(self, key: str, value: Any, n: int) -> np.ndarray:
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise self.fail(key, f"needs a list of {n} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.fail(key, f"needs {n} finite numbers, got {value!r}")
            out.append(float(v))
        return np.array(out)

    def number(self, key: str, value: Any, lo: float, hi: float, unit: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"needs a number in [{lo:g}, {hi:g}] {unit}, got {value!r}")
        if not (math.isfinite(value) and lo <= value <= hi):
            raise self.fail(key, f"{value:g} {unit} is out of range; use {lo:g} to {hi:g} {unit}")
        return float(value)

    # -- top level -----------------------------------------------------------------------

    def cell(self, raw: Any) -> CellConfig:
        if raw is None:
            raise self.fail("", "the file is empty; start from configs/cell.example.yaml")
        top = self.mapping("", raw, _TOP_KEYS)
        if top.get("version", 1) != 1:
            raise self.fail("version", f"unsupported version {top['version']!r}; this is version 1")
        name = top.get("name", "cell")
        if not isinstance(name, str):
            raise self.fail("name", "must be a string")
        if "devices" not in top:
            raise self.fail("devices", "missing; list the cell's devices under devices:")
        raw_devices = self.mapping("devices", top["devices"], top["devices"] or {})
        if not raw_devices:
            raise self.fail(
                "devices", "is empty; a cell needs its robots, grippers, heater, camera"
            )
        shared = top.get("robot_limits")
        devices = {str(n): self.device(str(n), d, shared) for n, d in raw_devices.items()}
        self.check_cell(devices)
        roles = self.plan_roles(top.get("plan_roles"), devices)
        return CellConfig(name=name, devices=devices, source=self.source, plan_roles=roles)

    def plan_roles(self, raw: Any, devices: Mapping[str, DeviceSpec]) -> dict[str, str]:
        robots = [d for d in devices.values() if d.kind == "robot"]
        if raw is None:
            grasping = [d.name for d in robots if d.role == "grasping"]
            drape = next(d.name for d in robots if d.role == "draping")
            return {"drape": drape, "grasp1": grasping[0], "grasp2": grasping[1]}
        roles = self.mapping("plan_roles", raw, tuple(PLAN_ROLES))
        out: dict[str, str] = {}
        for role, want in PLAN_ROLES.items():
            name = roles.get(role)
            spec = devices.get(str(name)) if name is not None else None
            if spec is None or spec.kind != "robot" or spec.role != want:
                fit = [d.name for d in robots if d.role == want]
                raise self.fail(
                    f"plan_roles.{role}",
                    f"must name a {want} robot, got {name!r}; {want} robots: {', '.join(fit)}",
                )
            out[role] = spec.name
        if len(set(out.values())) != len(out):
            raise self.fail("plan_roles", f"names one robot for two roles: {out}")
        return out

    def check_cell(self, devices: Mapping[str, DeviceSpec]) -> None:
        for role, count in REQUIRED_ROLES.items():
            have = [d.name for d in devices.values() if d.kind == "robot" and d.role == role]
            if len(have) != count:
                raise self.fail(
                    "devices",
                    f"a layup cell needs {count} {role} robot(s), found {len(have)} "
                    f"({', '.join(have) or 'none'}); add a device with kind: robot, role: {role}",
                )
        for d in devices.values():
            if d.kind == "gripper":
                target = devices.get(d.mounted_on or "")
                if target is None or target.kind != "robot":
                    robots = [r.name for r in devices.values() if r.kind == "robot"]
                    raise self.fail(
                        f"devices.{d.name}.mounted_on",
                        f"names no robot: {d.mounted_on!r}; robots in this cell: "
                        f"{', '.join(robots)}",
                    )
        carried = {d.mounted_on for d in devices.values() if d.kind == "gripper"}
        for d in devices.values():
            if d.kind == "robot" and d.role == "grasping" and d.name not in carried:
                raise self.fail(
                    "devices",
                    f"grasping robot {d.name!r} has no gripper; add a device with kind: gripper, "
                    f"mounted_on: {d.name}",
                )
        for kind in ("heater", "camera"):
            if not any(d.kind == kind for d in devices.values()):
                raise self.fail(
                    "devices", f"the cell has no {kind}; add a device with kind: {kind}"
                )

    # -- devices -------------------------------------------------------------------------

    def device(self, name: str, raw: Any, shared_limits: Any) -> DeviceSpec:
        key = f"devices.{name}"
        if not isinstance(raw, Mapping):
            raise self.fail(key, "must be a mapping with kind, driver and options")
        kind = raw.get("kind")
        if kind not in KINDS:
            raise self.fail(f"{key}.kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
        self.mapping(key, raw, _COMMON_KEYS + _KIND_KEYS[kind])
        driver = raw.get("driver")
        if not isinstance(driver, str) or "." not in driver:
            raise self.fail(
                f"{key}.driver",
                f"needs a driver name like 'can.heater' or 'pybullet.robot', got {driver!r}",
            )
        options = raw.get("options") or {}
        if not isinstance(options, Mapping):
            raise self.fail(f"{key}.options", "must be a mapping of driver options")
        spec: dict[str, Any] = {"name": name, "kind": kind, "driver": driver,
                                "options": dict(options)}  # fmt: skip
        if kind == "robot":
            role = raw.get("role")
            if role not in ROBOT_ROLES:
                raise self.fail(
                    f"{key}.role", f"must be one of {', '.join(ROBOT_ROLES)}, got {role!r}"
                )
            spec["role"] = role
            if "T_world_robot" not in raw:
                raise self.fail(
                    f"{key}.T_world_robot",
                    "missing; give the base pose as {xyz_m: [x, y, z], yaw_deg: a} or a 4x4",
                )
            spec["T_world_device"] = self.pose(f"{key}.T_world_robot", raw["T_world_robot"])
            spec["limits"] = self.robot_limits(key, shared_limits, raw.get("limits"))
        elif kind == "gripper":
            if not isinstance(raw.get("mounted_on"), str):
                raise self.fail(f"{key}.mounted_on", "missing; name the robot carrying it")
            spec["mounted_on"] = raw["mounted_on"]
            spec["limits"] = self.simple_limits(
                f"{key}.limits", raw.get("limits"), GripperLimits,
                {"max_air_pulse_s": (0.001, 10.0, "s"), "motion_timeout_s": (0.01, 60.0, "s")},
            )  # fmt: skip
        elif kind == "heater":
            spec["limits"] = self.simple_limits(
                f"{key}.limits", raw.get("limits"), HeaterLimits,
                {"min_setpoint_c": (-50.0, 300.0, "C"), "max_setpoint_c": (-50.0, 300.0, "C")},
            )  # fmt: skip
        else:
            if "T_world_camera" not in raw:
                raise self.fail(
                    f"{key}.T_world_camera",
                    "missing; give the optical-frame pose as {xyz_m, rpy_deg} or a 4x4",
                )
            spec["T_world_device"] = self.pose(f"{key}.T_world_camera", raw["T_world_camera"])
            spec["intrinsics"] = self.intrinsics(f"{key}.intrinsics", raw.get("intrinsics"))
        return DeviceSpec(**spec)

    def pose(self, key: str, raw: Any) -> np.ndarray:
        if isinstance(raw, list):
            if len(raw) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in raw):
                raise self.fail(key, "a matrix pose must be 4 rows of 4 numbers")
            T = np.vstack([self.numbers(key, r, 4) for r in raw])
            try:
                return check_pose(key, T)
            except ValueError as exc:
                raise self.fail(key, str(exc)) from None
        m = self.mapping(key, raw, ("xyz_m", "yaw_deg", "rpy_deg"))
        if "xyz_m" not in m:
            raise self.fail(f"{key}.xyz_m", "missing; give the position in metres")
        if "yaw_deg" in m and "rpy_deg" in m:
            raise self.fail(key, "give either yaw_deg or rpy_deg, not both")
        xyz = self.numbers(f"{key}.xyz_m", m["xyz_m"], 3)
        if np.any(np.abs(xyz) > 20.0):
            raise self.fail(f"{key}.xyz_m", f"{xyz.tolist()} m is not in a cell; use metres")
        if "rpy_deg" in m:
            r, p_, y = np.radians(self.numbers(f"{key}.rpy_deg", m["rpy_deg"], 3))
        else:
            r, p_ = 0.0, 0.0
            y = math.radians(self.number(f"{key}.yaw_deg", m.get("yaw_deg", 0.0), -360, 360, "deg"))
        T = np.eye(4)
        T[:3, :3] = rpy(r, p_, y)
        T[:3, 3] = xyz
        return check_pose(key, T)

    def robot_limits(self, key: str, shared: Any, own: Any) -> RobotLimits:
        merged: dict[str, Any] = {}
        for where, part in (("robot_limits", shared), (f"{key}.limits", own)):
            if part is not None:
                merged.update(self.mapping(where, part, _ROBOT_LIMIT_KEYS))
        where = f"{key}.limits" if own is not None else "robot_limits"
        if not merged:
            raise self.fail(
                "robot_limits",
                f"missing for {key}; copy the datasheet block from configs/cell.example.yaml",
            )
        model = merged.get("model", "iiwa14_r820")
        if model not in _DATASHEETS:
            raise self.fail(f"{where}.model", f"unknown robot model {model!r}; known: iiwa14_r820")
        sheet = _DATASHEETS[model]
        for k in ("joint_range_deg", "max_speed_deg_s", "max_torque_nm"):
            ceiling = np.array(getattr(sheet, k))
            if k not in merged:
                raise self.fail(
                    f"{where}.{k}", f"missing; the {model} datasheet gives {ceiling.tolist()}"
                )
            values = self.numbers(f"{where}.{k}", merged[k], N_JOINTS)
            for j in range(N_JOINTS):
                if not 0 < values[j] <= ceiling[j]:
                    raise self.fail(
                        f"{where}.{k}",
                        f"joint {j + 1} is {values[j]:g}, outside (0, {ceiling[j]:g}] (the {model} "
                        "datasheet); a configuration may tighten the datasheet, never loosen it",
                    )
        ws = merged.get("workspace_m")
        if ws is None:
            raise self.fail(
                f"{where}.workspace_m",
                "missing; give {lower: [x, y, z], upper: [x, y, z]} in the robot base frame",
            )
        ws = self.mapping(f"{where}.workspace_m", ws, ("lower", "upper"))
        lower = self.numbers(f"{where}.workspace_m.lower", ws.get("lower"), 3)
        upper = self.numbers(f"{where}.workspace_m.upper", ws.get("upper"), 3)
        if np.any(lower >= upper):
            raise self.fail(f"{where}.workspace_m", "lower must be below upper on every axis")
        k_lo, k_hi = sheet.stiffness_n_m
        stiff = self.numbers(f"{where}.stiffness_n_m", merged.get("stiffness_n_m", [k_lo, k_hi]), 2)
        if not (k_lo <= stiff[0] <= stiff[1] <= k_hi):
            raise self.fail(
                f"{where}.stiffness_n_m",
                f"{stiff.tolist()} N/m must be [min, max] within [{k_lo:g}, {k_hi:g}] N/m",
            )
        fmax = self.number(
            f"{where}.max_contact_force_n",
            merged.get("max_contact_force_n", sheet.max_contact_force_n),
            1.0, sheet.max_contact_force_n, "N",
        )  # fmt: skip
        return RobotLimits.from_degrees(
            self.numbers("joint_range_deg", merged["joint_range_deg"], N_JOINTS),
            self.numbers("max_speed_deg_s", merged["max_speed_deg_s"], N_JOINTS),
            self.numbers("max_torque_nm", merged["max_torque_nm"], N_JOINTS),
            workspace_lower_m=lower,
            workspace_upper_m=upper,
            stiffness_min_n_m=float(stiff[0]),
            stiffness_max_n_m=float(stiff[1]),
            max_contact_force_n=fmax,
        )

    def simple_limits(
        self, key: str, raw: Any, cls: type, ranges: Mapping[str, tuple[float, float, str]]
    ) -> Any:
        if raw is None:
            return cls()
        m = self.mapping(key, raw, ranges)
        values = {k: self.number(f"{key}.{k}", v, *ranges[k]) for k, v in m.items()}
        try:
            return cls(**values)
        except ValueError as exc:
            raise self.fail(key, str(exc)) from None

    def intrinsics(self, key: str, raw: Any) -> CameraIntrinsics:
        if raw is None:
            raise self.fail(
                key, "missing; give {width, height, hfov_deg} or {width, height, fx, fy, cx, cy}"
            )
        m = self.mapping(key, raw, ("width", "height", "hfov_deg", "fx", "fy", "cx", "cy"))
        w = int(self.number(f"{key}.width", m.get("width"), 1, 10000, "px"))
        h = int(self.number(f"{key}.height", m.get("height"), 1, 10000, "px"))
        if "hfov_deg" in m:
            if any(k in m for k in ("fx", "fy", "cx", "cy")):
                raise self.fail(key, "give either hfov_deg or fx, fy, cx, cy, not both")
            return CameraIntrinsics.from_fov(
                w, h, self.number(f"{key}.hfov_deg", m["hfov_deg"], 1, 170, "deg")
            )
        vals = {
            k: self.number(f"{key}.{k}", m.get(k), 0.0, 1e5, "px") for k in ("fx", "fy", "cx", "cy")
        }
        try:
            return CameraIntrinsics(w, h, **vals)
        except ValueError as exc:
            raise self.fail(key, str(exc)) from None


# -- building ----------------------------------------------------------------------------


def build_device(spec: DeviceSpec, *, source: str | None = None, **shared: Any) -> Device:
    """Construct (not connect) the device a spec describes.

    Args:
        spec: The device spec.
        source: The configuration file, for messages.
        **shared: Objects the cell shares between drivers (e.g. an emulated world), passed to
            drivers whose constructors take them.

    Raises:
        DriverUnavailable: The driver belongs to a known family but is not installed.
        ConfigError: Unknown driver, a driver of the wrong kind, or a bad driver option.
    """
    from cell.hal.camera import DepthCamera
    from cell.hal.gripper import Gripper
    from cell.hal.heater import Heater
    from cell.hal.robot import Robot

    base = {"robot": Robot, "gripper": Gripper, "heater": Heater, "camera": DepthCamera}[spec.kind]
    key = f"devices.{spec.name}"
    try:
        cls = registry.load(spec.driver)
    except DriverNotInstalled as exc:
        raise DriverUnavailable(f"{key}.driver", str(exc), source=source) from exc
    except DriverNotFound as exc:
        raise ConfigError(f"{key}.driver", str(exc), source=source) from exc
    if not issubclass(cls, base):
        raise ConfigError(
            f"{key}.driver",
            f"driver {spec.driver!r} makes a {cls.kind}, but this device is a {spec.kind}; "
            f"pick a {spec.kind} driver",
            source=source,
        )
    try:
        return cls.from_options(spec.name, spec.options, **spec.context(), **shared)
    except DriverOptionError as exc:
        raise ConfigError(f"{key}.options.{exc.key}", str(exc), source=source) from exc


def build_cell(config: CellConfig, **shared: Any) -> dict[str, Device]:
    """Construct every device of the cell (see :func:`build_device`); none is connected yet."""
    devices: dict[str, Device] = {}
    try:
        for spec in config.devices.values():
            devices[spec.name] = build_device(spec, source=config.source, **shared)
    except BaseException:
        for d in devices.values():
            d.close()
        raise
    return devices
