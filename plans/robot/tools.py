"""End effectors on the iiwa flange: the draping roller with its TCP candidates and the gripper.

Geometry, TCP frames (``T_flange_tcp``), payload and collision spheres in the flange frame; no
kinematics and no collision queries happen here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from plans.errors import LayupError
from plans.robot.model import Payload
from plans.robot.se3 import make_transform, translation


@dataclass(frozen=True)
class ToolSpheres:
    """Spheres approximating a tool, in the flange frame.

    Attributes:
        centers_flange: sphere centres (m), shape (m, 3).
        radii: sphere radii (m), shape (m,).
        contact: (m,) bool; True for spheres of the working surface (the roller), which touch
            the part by design and so are only required not to penetrate it (no clearance).
    """

    centers_flange: np.ndarray
    radii: np.ndarray
    contact: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centers_flange, dtype=float).reshape(-1, 3)
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        k = np.asarray(self.contact, dtype=bool).reshape(-1)
        if not (len(c) == len(r) == len(k)) or np.any(r <= 0.0) or not np.all(np.isfinite(c)):
            raise LayupError("tool spheres need matching centres, positive radii and flags")
        for name, arr in (("centers_flange", c), ("radii", r), ("contact", k)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


class Tool(Protocol):
    """What the robot model, IK and collision check need from an end effector."""

    @property
    def T_flange_tcp(self) -> np.ndarray:
        """The default TCP in the flange frame, (4, 4)."""
        ...

    @property
    def payload(self) -> Payload:
        """Mass and centre of mass, for gravity torques."""
        ...

    def spheres(self) -> ToolSpheres:
        """Collision spheres in the flange frame."""
        ...


def _positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0.0:
        raise LayupError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Roller:
    """A cylindrical draping roller on a fork below the flange.

    The roller axle is parallel to the flange y axis, ``axle_offset_m`` along the flange z axis.
    A TCP sits on the contact circle (the roller's mid-width section) at angle ``theta`` about
    the axle, measured from the flange z axis towards the flange x axis. Its frame (Sec. 7.6):
    z radially outward (into the part it presses), y along the axle, x tangential (the rolling
    direction). A waypoint frame is matched by this TCP frame, so a waypoint's z axis is the
    direction in which the roller presses, i.e. into the mold surface.

    Attributes:
        diameter_m: roller diameter (m).
        width_m: roller width along the axle (m).
        axle_offset_m: distance from the flange to the axle along the flange z axis (m).
        mass_kg: mass of roller and fork (kg).
        max_tcp_angle_rad: TCP candidates lie within +- this angle of theta = 0, where the
            fork does not block the contact.
        contact_allowance_m: how far the working-surface spheres are shrunk below the roller
            radius, so that pressing on a flat or convex part is not reported as a collision
            while a concave feature under the roller is.
    """

    diameter_m: float = 0.050
    width_m: float = 0.040
    axle_offset_m: float = 0.120
    mass_kg: float = 1.2
    max_tcp_angle_rad: float = np.deg2rad(90.0)
    contact_allowance_m: float = 0.002

    def __post_init__(self) -> None:
        for name in ("diameter_m", "width_m", "axle_offset_m", "mass_kg", "max_tcp_angle_rad"):
            _positive(name, getattr(self, name))
        if self.axle_offset_m <= self.radius_m:
            raise LayupError("axle_offset_m must exceed the roller radius (the roller is below)")
        if not 0.0 <= self.contact_allowance_m < self.radius_m:
            raise LayupError("contact_allowance_m must lie in [0, radius)")
        if self.max_tcp_angle_rad > np.pi:
            raise LayupError("max_tcp_angle_rad must be at most pi")

    @property
    def radius_m(self) -> float:
        """Roller radius (m)."""
        return 0.5 * self.diameter_m

    @property
    def T_flange_axle(self) -> np.ndarray:
        """Pose of the axle centre in the flange frame (axle along its y axis)."""
        return translation(0.0, 0.0, self.axle_offset_m)

    def tcp(self, theta_rad: float) -> np.ndarray:
        """Return ``T_flange_tcp`` (4, 4) of the contact-circle TCP at angle ``theta_rad``."""
        s, c = np.sin(theta_rad), np.cos(theta_rad)
        z = np.array([s, 0.0, c])
        y = np.array([0.0, 1.0, 0.0])
        x = np.array([c, 0.0, -s])
        p = self.T_flange_axle[:3, 3] + self.radius_m * z
        return make_transform(np.column_stack([x, y, z]), p)

    @property
    def T_flange_tcp(self) -> np.ndarray:
        """The default TCP: straight below the axle (theta = 0)."""
        return self.tcp(0.0)

    def tcp_candidates(self, step_rad: float = np.deg2rad(10.0)) -> tuple[np.ndarray, np.ndarray]:
        """Return TCP candidates on the contact circle every ``step_rad`` (Sec. 7.6).

        Returns:
            ``(theta (k,), T_flange_tcp (k, 4, 4))``, symmetric about theta = 0, within
            ``max_tcp_angle_rad``.
        """
        _positive("step_rad", step_rad)
        n = int(np.floor(self.max_tcp_angle_rad / step_rad + 1e-9))
        theta = step_rad * np.arange(-n, n + 1)
        return theta, np.array([self.tcp(t) for t in theta])

    @property
    def payload(self) -> Payload:
        """Roller and fork as a point mass halfway to the axle."""
        return Payload(self.mass_kg, np.array([0.0, 0.0, 0.6 * self.axle_offset_m]))

    def spheres(self) -> ToolSpheres:
        """Spheres for the fork (clearance applies) and the roller (contact surface)."""
        r_fork = 0.02
        top, bottom = 0.02, self.axle_offset_m - self.radius_m - r_fork - 0.005
        n_fork = max(1, int(np.ceil((bottom - top) / r_fork)) + 1) if bottom > top else 1
        z_fork = np.linspace(top, max(bottom, top), n_fork)
        centers = [np.array([0.0, 0.0, z]) for z in z_fork]
        radii = [r_fork] * n_fork
        contact = [False] * n_fork
        # Fork cheeks beside both ends of the roller, at axle height.
        cheek = 0.5 * self.width_m + 0.008
        for y in (-cheek, cheek):
            centers.append(np.array([0.0, y, self.axle_offset_m]))
            radii.append(0.008)
            contact.append(False)
        # The roller body: spheres on the axle, spaced so that they cover the width.
        r_roll = self.radius_m - self.contact_allowance_m
        half = max(0.5 * self.width_m - r_roll, 0.0)
        n_roll = max(1, int(np.ceil(2.0 * half / r_roll)) + 1) if half > 0.0 else 1
        for y in np.linspace(-half, half, n_roll):
            centers.append(np.array([0.0, y, self.axle_offset_m]))
            radii.append(r_roll)
            contact.append(True)
        return ToolSpheres(np.array(centers), np.array(radii), np.array(contact))


@dataclass(frozen=True)
class Gripper:
    """A two-finger parallel gripper with an air-jet channel; TCP between the fingertips.

    Attributes:
        length_m: flange to the TCP between the fingertips along the flange z axis (m).
        opening_m: finger opening (m); fingers move along the flange y axis.
        mass_kg: gripper mass (kg).
    """

    length_m: float = 0.160
    opening_m: float = 0.040
    mass_kg: float = 1.0

    def __post_init__(self) -> None:
        for name in ("length_m", "opening_m", "mass_kg"):
            _positive(name, getattr(self, name))
        if self.length_m < 0.08:
            raise LayupError("gripper length_m must be at least 0.08 m (the gripper body)")

    @property
    def T_flange_tcp(self) -> np.ndarray:
        """TCP between the fingertips, axes parallel to the flange's."""
        return translation(0.0, 0.0, self.length_m)

    @property
    def payload(self) -> Payload:
        """The gripper as a point mass a third of the way to the TCP."""
        return Payload(self.mass_kg, np.array([0.0, 0.0, self.length_m / 3.0]))

    def spheres(self) -> ToolSpheres:
        """Spheres for the gripper body and both fingers (clearance applies to all)."""
        body = [np.array([0.0, 0.0, 0.04]), np.array([0.0, 0.0, 0.08])]
        radii = [0.04, 0.035]
        z_f = np.linspace(0.11, self.length_m, max(2, int(np.ceil((self.length_m - 0.11) / 0.02))))
        for y in (-0.5 * self.opening_m - 0.008, 0.5 * self.opening_m + 0.008):
            for z in z_f:
                body.append(np.array([0.0, y, z]))
                radii.append(0.008)
        return ToolSpheres(np.array(body), np.array(radii), np.zeros(len(radii), dtype=bool))
