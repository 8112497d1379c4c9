"""The setup phase's registration: camera first, then touch, on the HAL only (paper Sec. 4.2).

The depth camera finds the mold within millimetres (:mod:`cell.registration.camera`); the
draping robot then touches it where the touches constrain the pose best and a rigid fit makes
it exact (:mod:`cell.registration.touch`). Nothing here knows whether the cell is emulated.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from cell.hal.camera import DepthCamera
from cell.hal.clock import Clock
from cell.hal.errors import HalError
from cell.hal.robot import Robot
from cell.registration import touch as tm
from cell.registration.camera import CameraEstimate, Prior, capture_cloud, register_camera
from cell.registration.errors import RegistrationError
from plans.motion.limits import MotionLimits

#: Frames the camera registration fuses (per-pixel median).
N_FRAMES = 3
#: Touches the draping robot makes.
N_TOUCHES = 8


def displacement(T_world_mold_nominal: np.ndarray, T_world_mold: np.ndarray) -> dict:
    """The mold's displacement from its nominal pose, in the nominal mold frame.

    ``{"x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"}`` of
    ``T_nominal_measured = inv(T_world_mold_nominal) @ T_world_mold`` (roll-pitch-yaw about
    fixed x, y, z).
    """
    from scipy.spatial.transform import Rotation

    D = np.linalg.inv(T_world_mold_nominal) @ T_world_mold
    roll, pitch, yaw = Rotation.from_matrix(D[:3, :3]).as_euler("xyz", degrees=True)
    x, y, z = D[:3, 3] * 1e3
    return {"x_mm": round(float(x), 4), "y_mm": round(float(y), 4), "z_mm": round(float(z), 4),
            "roll_deg": round(float(roll), 5), "pitch_deg": round(float(pitch), 5),
            "yaw_deg": round(float(yaw), 5)}  # fmt: skip


@dataclass(frozen=True, eq=False)
class Registration:
    """Where the mold stands, as measured, and how.

    Attributes:
        T_world_mold_nominal: Where the plan put it, 4x4.
        T_world_mold: The measured pose (camera plus touch), 4x4.
        camera: The camera's estimate.
        fit: The touch fit.
        touches: Every touch.
        times_s: Wall time of each phase, s (``camera_s``, ``touch_plan_s``, ``touch_s``,
            ``fit_s``).
    """

    T_world_mold_nominal: np.ndarray
    T_world_mold: np.ndarray
    camera: CameraEstimate
    fit: tm.TouchFit
    touches: tuple[tm.Touch, ...]
    times_s: dict = field(default_factory=dict)

    @property
    def T_nominal_measured(self) -> np.ndarray:
        """The measured mold frame in the nominal one, 4x4."""
        return np.linalg.inv(self.T_world_mold_nominal) @ self.T_world_mold

    def to_json(self) -> dict:
        """What ``layup register`` prints (less ``replanned``)."""
        touched = [
            {"probe": t.probe.label, "met": t.axle_world is not None,
             "residual_mm": None if math.isnan(r) else round(float(r) * 1e3, 4),
             "kept": bool(k), "force_n": round(t.force_n, 3)}
            for t, r, k in zip(self.touches, self.fit.residuals_m, self.fit.inliers, strict=True)
        ]  # fmt: skip
        return {
            "estimated": displacement(self.T_world_mold_nominal, self.T_world_mold),
            "camera_only": displacement(self.T_world_mold_nominal, self.camera.T_world_mold),
            "fitness": round(self.camera.fitness, 4),
            "rmse_mm": round(self.camera.rmse_m * 1e3, 4),
            "coverage": round(self.camera.coverage, 4),
            "touch_points": len([t for t in self.touches if t.axle_world is not None]),
            "touch_rmse_mm": round(self.fit.rmse_m * 1e3, 4),
            "touches": touched,
            "T_world_mold": np.round(self.T_world_mold, 9).tolist(),
            "time_s": round(sum(self.times_s.values()), 3),
            "times_s": {k: round(v, 3) for k, v in self.times_s.items()},
        }


def register_mold(
    camera: DepthCamera,
    robot: Robot,
    clock: Clock,
    mold,
    roller,
    T_world_robot: np.ndarray,
    T_world_mold_nominal: np.ndarray,
    limits: MotionLimits,
    seed: int = 0,
    prior: Prior | None = None,
    n_frames: int = N_FRAMES,
    n_touches: int = N_TOUCHES,
) -> Registration:
    """Register the mold: camera, then touches by the draping ``robot``, then the fit.

    The robot starts and ends where it holds now; the devices must be active.

    Raises:
        RegistrationError: weak or ambiguous evidence (camera), too few or disagreeing
            touches, or touches that leave the pose unconstrained: one line each.
    """
    times = {}
    t = time.perf_counter()
    try:
        cloud = capture_cloud(camera, n_frames)
    except HalError as exc:
        raise RegistrationError(f"camera {camera.name!r} gave no frame ({exc}); check the "
                                "camera and register again") from None  # fmt: skip
    est = register_camera(cloud, mold, T_world_mold_nominal, prior or Prior(), seed,
                          viewpoint_world=np.asarray(camera.T_world_camera)[:3, 3])  # fmt: skip
    times["camera_s"] = time.perf_counter() - t
    t = time.perf_counter()
    T_mold_robot = np.linalg.inv(est.T_world_mold) @ np.asarray(T_world_robot, float)
    planner = tm.ProbePlanner(mold, roller, T_mold_robot, limits)
    q_home = np.array(robot.commanded_position())
    candidates = tm.candidate_probes(mold, radius_m=roller.radius_m, surface=_surface(mold))
    tour = tm.plan_touches(planner, candidates, q_home, n_touches,
                           scale_m=_scale(mold))  # fmt: skip
    times["touch_plan_s"] = time.perf_counter() - t
    t = time.perf_counter()
    touches = tm.touch(robot, clock, tour, planner, T_world_robot, limits)
    times["touch_s"] = time.perf_counter() - t
    t = time.perf_counter()
    fit = tm.fit_touches(touches, _surface(mold), roller.radius_m, est.T_world_mold,
                         scale_m=_scale(mold))  # fmt: skip
    times["fit_s"] = time.perf_counter() - t
    return Registration(np.asarray(T_world_mold_nominal, float), fit.T_world_mold, est, fit,
                        tuple(touches), times)  # fmt: skip


def _scale(mold) -> float:
    """A lever of the mold's size (m): half the larger side of its footprint."""
    fp = mold.footprint
    return 0.5 * max(fp.u_max - fp.u_min, fp.v_max - fp.v_min)


_SURFACES: dict[tuple[str, str], tm.MoldSurface] = {}


def _surface(mold) -> tm.MoldSurface:
    """The mold's exact surface, built once per mold (its name and source fix its geometry)."""
    key = (mold.name, str(mold.source))
    s = _SURFACES.get(key)
    if s is None:
        s = _SURFACES[key] = tm.MoldSurface(*mold.mesh_arrays())
    return s
