"""Ply material and process parameters, in SI units.

Plain frozen dataclasses that validate on construction. The job parser converts the YAML's
millimetres and degrees into these once; nothing downstream sees mm or degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from plans.errors import JobError


def _check_range(name: str, value: float, lo: float, hi: float, unit: str) -> None:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise JobError(f"{name} = {value:g} {unit} is out of range; use {lo:g} to {hi:g} {unit}")


@dataclass(frozen=True)
class Material:
    """A woven prepreg ply.

    The shear and bending energies are the paper's exponential fits (Eq. 4 and 5) in the
    angle between neighbouring links (rad): ``U_shear = shear_a * exp(-shear_b * theta)`` and
    ``U_bend = bend_a1 * exp(-bend_b1 * theta) + bend_a2 * exp(-bend_b2 * theta)``.

    Attributes:
        name: Label shown in reports.
        areal_mass_kg_m2: Mass per area of the ply with its resin, kg/m^2 (a 200 g/m^2 carbon
            twill with 40 % resin by weight is about 0.33).
        thickness_m: Cured ply thickness, m.
        spring_k_n_m: Linear spring constant of one mesh link, N/m (energy ``k * dx**2``).
        shear_a, shear_b: Eq. 4 coefficients.
        bend_a1, bend_b1, bend_a2, bend_b2: Eq. 5 coefficients.
        locking_angle_rad: Shear angle beyond which the fabric locks and wrinkles, rad.
        fit_link_length_m: Mesh link length at which the Eq. 4-5 fits are taken to hold, m.
            The particle model rescales the fits to other link lengths so that the energy per
            area at a given curvature and shear does not depend on the mesh.
        shear_energy_scale_j: Joules per unit of the Eq. 4 fit, per cell corner at
            ``fit_link_length_m`` (the fit read as N mm = mJ, as a bias-extension integral
            of N over mm gives).
        bend_energy_scale_j: Joules per unit of the Eq. 5 fit, per hinge at
            ``fit_link_length_m``. The default is calibrated so that a strip of this material
            has a cantilever bending length (ASTM D1388) of ``bending_length_m``; see
            ``docs/drape-model.md`` and ``plans.drape.solver.calibrate_bend_scale``.
        bend_smoothing_rad: Width of the pseudo-Huber smoothing that removes the Eq. 5 kink
            at a straight link pair, rad; below it the hinge behaves like an elastic beam.
        bend_linear_above_rad: Deflection per hinge (rad, at ``fit_link_length_m``) beyond which
            the Eq. 5 exponentials continue linearly: past a right angle, outside the range a
            cantilever test measures, the fit's steep term would otherwise reach 1e10 units.
        bending_length_m: Cantilever bending length the default ``bend_energy_scale_j`` was
            calibrated for, m (documentation of the calibration; not read by the model).
    """

    name: str = "woven-prepreg"
    areal_mass_kg_m2: float = 0.33
    thickness_m: float = 0.25e-3
    spring_k_n_m: float = 2000.0
    shear_a: float = 9.132
    shear_b: float = 4.485
    bend_a1: float = 1.124e10
    bend_b1: float = 15.34
    bend_a2: float = 0.06109
    bend_b2: float = 1.1386
    locking_angle_rad: float = math.radians(45.0)
    fit_link_length_m: float = 0.025
    shear_energy_scale_j: float = 1.0e-3
    bend_energy_scale_j: float = 0.1203
    bend_smoothing_rad: float = 0.05
    bend_linear_above_rad: float = 1.6
    bending_length_m: float = 0.065

    def __post_init__(self) -> None:
        _check_range("material.areal_mass_kg_m2", self.areal_mass_kg_m2, 1e-3, 10.0, "kg/m^2")
        _check_range("material.thickness_mm", self.thickness_m * 1e3, 0.01, 5.0, "mm")
        _check_range("material.spring_k_n_m", self.spring_k_n_m, 1e-3, 1e7, "N/m")
        _check_range(
            "material.locking_angle_deg", math.degrees(self.locking_angle_rad), 1.0, 89.0, "deg"
        )
        _check_range("material.fit_link_length_mm", self.fit_link_length_m * 1e3, 1.0, 500.0, "mm")
        _check_range("material.shear_energy_scale_j", self.shear_energy_scale_j, 0.0, 1e3, "J")
        _check_range("material.bend_energy_scale_j", self.bend_energy_scale_j, 0.0, 1e3, "J")
        # Angles are checked in degrees, the unit the job file writes them in.
        _check_range(
            "material.bend_smoothing_deg", math.degrees(self.bend_smoothing_rad), 0.05, 28.0, "deg"
        )
        _check_range(
            "material.bend_linear_above_deg",
            math.degrees(self.bend_linear_above_rad),
            28.0,
            172.0,
            "deg",
        )
        _check_range("material.bending_length_mm", self.bending_length_m * 1e3, 1.0, 1e3, "mm")


@dataclass(frozen=True)
class Process:
    """Process parameters of the drape (paper Sec. 4.1 gives the bounds checked here).

    Attributes:
        drape_force_n: Roller contact force, N, in [15, 30].
        roller_speed_mps: Maximum Cartesian speed of the roller, m/s, at most 0.05.
        air_temperature_c: Heater air temperature, deg C.
        impedance_stiffness_n_m: Cartesian stiffness (x, y, z) of the draping tool, N/m,
            each in [1500, 3000].
        roller_width_m: Width of the cylindrical roller, m; drape paths are spaced by it.
        roller_diameter_m: Diameter of the roller, m.
        waypoint_spacing_m: Distance between consecutive drape-path waypoints, m.
    """

    drape_force_n: float = 20.0
    roller_speed_mps: float = 0.03
    air_temperature_c: float = 45.0
    impedance_stiffness_n_m: tuple[float, float, float] = field(default=(3000.0, 3000.0, 2000.0))
    roller_width_m: float = 0.04
    roller_diameter_m: float = 0.05
    waypoint_spacing_m: float = 0.01

    def __post_init__(self) -> None:
        _check_range("process.drape_force_n", self.drape_force_n, 15.0, 30.0, "N")
        _check_range("process.roller_speed_mm_s", self.roller_speed_mps * 1e3, 1.0, 50.0, "mm/s")
        _check_range("process.air_temperature_c", self.air_temperature_c, 20.0, 60.0, "C")
        if len(self.impedance_stiffness_n_m) != 3:
            raise JobError("process.impedance_stiffness_n_m needs three values (x, y, z)")
        for axis, k in zip("xyz", self.impedance_stiffness_n_m, strict=True):
            _check_range(f"process.impedance_stiffness_n_m ({axis})", k, 1500.0, 3000.0, "N/m")
        _check_range("process.roller_width_mm", self.roller_width_m * 1e3, 5.0, 200.0, "mm")
        _check_range("process.roller_diameter_mm", self.roller_diameter_m * 1e3, 5.0, 200.0, "mm")
        _check_range("process.waypoint_spacing_mm", self.waypoint_spacing_m * 1e3, 1.0, 50.0, "mm")
