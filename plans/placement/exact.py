"""Layer 2 of robot placement (Sec. 7.7.2): exact evaluation of a base pose by constrained IK.

Solves every waypoint of every path with warm starts, under a chosen constraint sequence, and
gives up on a sample after a failure budget. It never searches over placements.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from plans.errors import LayupError
from plans.placement.tasks import Task
from plans.placement.types import Evaluation, Failure, Placement
from plans.robot.ik import (
    ConstrainedIk,
    ConstraintSequence,
    IkSettings,
    IkTarget,
    path_twists,
    pinv_apply,
    solve_path,
    unjamming_flips,
)
from plans.robot.model import N_JOINTS, Iiwa14, manipulability_single
from plans.robot.se3 import invert
from plans.robot.spheres import (
    DistanceField,
    SphereModel,
    SphereSet,
    arm_spheres,
    tool_sphere_set,
)
from plans.robot.tcp_assignment import assign_tcps, flange_poses

if TYPE_CHECKING:
    from plans.robot.tools import Tool


_SEED_TABLE = 6000
_SALT_TABLE = 0x7AB1E
# Node cost of a TCP orientation the capability map rejects at the placement: above any sum
# of flange tilts along a path, below a tool-mold collision.
_UNREACHED_COST = 1e3
# ... and of one that puts the wrist centre within _SHELL_MARGIN_M of the reachable shell's
# edge (joint 4 near a limit, where the next waypoint may already be out of reach).
_EDGE_COST = 10.0
SHELL_MARGIN_M = 0.03
# Clearance layer 2 requires of every non-contact sphere (the TCP assignment keeps 5 mm).
IK_CLEARANCE_M = 0.003


def _solved(res) -> int:
    return sum(r.success for r in res.results)


def placement_spheres(robot: Iiwa14, tool: Tool) -> SphereModel:
    """Arm and tool spheres without the base link's.

    The base is bolted to the table (z = 0, solid in the mold's field), so its own spheres
    always touch it; the feasible set keeps the base clear of the mold instead.
    """
    arm = arm_spheres(robot)
    keep = arm.link > 0
    arm = SphereSet(arm.link[keep], arm.centers_link[keep], arm.radii[keep], arm.contact[keep])
    return SphereModel(robot, spheres=SphereSet.concat(arm, tool_sphere_set(robot, tool)))


@dataclasses.dataclass
class _Tally:
    """Running figures of one evaluation: waypoints solved, manipulability, speed, torque."""

    solved: int = 0
    min_sigma: float = np.inf
    speed_ratio: float = 0.0
    torque_ratio: float = 0.0


class ExactEvaluator:
    """Evaluates placements of one robot for one task; one instance per process.

    Args:
        task: what the robot must do.
        tool: its end effector (roller or gripper); sets payload and collision spheres.
        field: the mold's distance field (mold frame).
        sequence: how the IK applies the constraints (Table 7).
        max_failures: stop a sample after this many failed waypoints (the paper: two).
        settings: IK settings; by default the task's force, delta = 0.01 and a 3 mm fork
            clearance (the TCP assignment keeps 5 mm, leaving room for the cone's tilt).
        seed: seed of the IK's random restarts and of the start-configuration table.
        cmap: optionally the capability map; then a stroke that fails with the task's TCPs
            is retried with TCPs assigned again for this placement, the map marking which
            candidate orientations the arm can reach from here (:meth:`guided_targets`).
    """

    def __init__(
        self,
        task: Task,
        tool,
        field: DistanceField | None,
        sequence: ConstraintSequence = ConstraintSequence.SUCCESSIVE,
        max_failures: int = 2,
        settings: IkSettings | None = None,
        seed: int = 0,
        cmap=None,
    ) -> None:
        if max_failures < 1:
            raise LayupError("max_failures must be >= 1")
        self.task = task
        self.tool = tool
        self.field = field
        self.sequence = sequence
        self.max_failures = max_failures
        self.settings = settings or IkSettings(
            contact_force_n=task.force_n,
            min_manipulability=0.01,
            clearance_m=IK_CLEARANCE_M,
            max_restarts=6,
        )
        self.cmap = cmap
        self.retry_alternative_guided = True
        self.robot = Iiwa14(payload=tool.payload)
        self.spheres = placement_spheres(self.robot, tool)
        self.seed = seed
        rng = np.random.default_rng([seed, _SALT_TABLE])
        Q = self.robot.random_configurations(rng, _SEED_TABLE)
        T = self.robot.fk_batch(Q)
        self._table_q = Q
        self._table_p = T[:, :3, 3]
        self._table_z = T[:, :3, 2]
        self._table_y = T[:, :3, 1]
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the IK's compiled kernels now, before any search forks its workers.

        Each process otherwise loads them (about 0.1-0.3 s) with its first waypoint, inside
        the time to the first placement.
        """
        if self.task.T_mold_waypoints and len(self.task.T_mold_waypoints[0]):
            placement = Placement(0.0, 0.0, 0.0)
            self._ik(placement, 0).load_kernels(self.targets(placement, 0)[0], self._table_q[0])

    def start_guess(
        self,
        T_base_flange: np.ndarray,
        solved: list[tuple[np.ndarray, np.ndarray]] | None = None,
        other_than: np.ndarray | None = None,
    ) -> np.ndarray:
        """A start configuration for a cold waypoint (7,).

        The nearest flange pose among the configurations already solved for this placement
        (a neighbouring stroke: same branch, few iterations) or, failing a close one, from a
        fixed random table. ``other_than`` asks for a table entry on another branch (some
        joint more than 1 rad away from it), for a retry.
        """
        if solved and other_than is None:
            P = np.array([T[:3, 3] for T, _ in solved[-64:]])
            d = np.linalg.norm(P - T_base_flange[:3, 3], axis=1)
            k = int(np.argmin(d))
            if d[k] < 0.05:
                return solved[-64:][k][1].copy()
        d = np.linalg.norm(self._table_p - T_base_flange[:3, 3], axis=1)
        d = d + 0.1 * (1.0 - self._table_z @ T_base_flange[:3, 2])
        d = d + 0.05 * (1.0 - self._table_y @ T_base_flange[:3, 1])
        if other_than is not None:
            far = np.abs(self._table_q - other_than).max(axis=1) > 1.0
            d = np.where(far, d, np.inf)
        return self._table_q[int(np.argmin(d))].copy()

    def _ik(self, placement: Placement, k: int) -> ConstrainedIk:
        return ConstrainedIk(
            self.robot,
            self.settings,
            self.spheres if self.field is not None else None,
            self.field,
            placement.T_mold_robot,
            sequence=self.sequence,
            seed=np.random.default_rng([self.seed, k]),
        )

    def targets(self, placement: Placement, path: int, alternative: bool = False) -> list[IkTarget]:
        """The IK targets of one path in the base frame of ``placement``.

        ``alternative`` takes the task's alternative frames and TCPs of the path.
        """
        T_rm = placement.T_robot_mold
        if alternative:
            T_wp = self.task.alternatives[0][path]
            tcps = self.task.alternatives[1][path]
        else:
            T_wp = self.task.T_mold_waypoints[path]
            tcps = self.task.T_flange_tcp[path]
        return [
            IkTarget(T_rm @ T, tcp, self.task.cone_rad) for T, tcp in zip(T_wp, tcps, strict=True)
        ]

    def guided_targets(
        self, placement: Placement, path: int, alternative: bool = False
    ) -> list[IkTarget] | None:
        """The path's IK targets with TCPs assigned for this placement, or None.

        The task's TCP assignment is placement-free (the flange as near vertical as it can
        be, Sec. 7.6), which on a vertical face leaves the approach direction to chance. Here
        the same shortest path over the TCP candidates and cone tilts also pays for every
        orientation the capability map rejects from this base, so it keeps the flange upright
        where it can and turns it towards reachable orientations where it must. None when
        there is no map, no candidates, or the assignment would not change. ``alternative``
        assigns them for the task's alternative frames (the roller turned half a turn).
        """
        task = self.task
        if self.cmap is None or task.tcp_candidates is None or task.cone_tilts is None:
            return None
        if alternative and task.alternatives is None:
            return None
        T_wp = (task.alternatives[0] if alternative else task.T_mold_waypoints)[path]
        T_own = (task.alternatives[1] if alternative else task.T_flange_tcp)[path]
        T_c, tilts = task.tcp_candidates, task.cone_tilts
        n, m = len(T_wp), len(T_c) * len(tilts)
        T_f = flange_poses(T_wp, T_c, tilts).reshape(n * m, 4, 4)
        T_b = np.einsum("ij,njk->nik", placement.T_robot_mold, T_f)
        reached = np.asarray(self.cmap.accepts(T_b)).reshape(n, m)
        margin = self.cmap.shell_margin(T_b).reshape(n, m)
        edge = np.clip((SHELL_MARGIN_M - margin) / SHELL_MARGIN_M, 0.0, 1.0)
        penalty = _UNREACHED_COST * ~reached + _EDGE_COST * edge
        a = assign_tcps(
            T_wp,
            T_c,
            tilts,
            field=self.field,
            tool_spheres=task.tool_spheres,
            clearance_m=task.clearance_m,
            node_penalty=penalty,
        )
        if np.allclose(a.T_flange_tcp, T_own):
            return None
        T_rm = placement.T_robot_mold
        # The IK aims at the tilt the assignment found reachable: the cone's centre may lie
        # outside the arm's reach where a tilted orientation of the same TCP does not.
        return [
            IkTarget(T_rm @ T, tcp, task.cone_rad, float(tilt))
            for T, tcp, tilt in zip(T_wp, a.T_flange_tcp, a.tilt_rad, strict=True)
        ]

    def _pose_figures(self, q: np.ndarray, T_flange_tcp: np.ndarray):
        """``(T, J, manipulability, torque ratio)`` of a solved configuration at its TCP.

        The torque ratio is the largest |tau| / tau_max under gravity and the task's force
        along the TCP's z axis.
        """
        T, J = self.robot.kinematics(q, T_flange_tcp)
        F = np.zeros(6)
        F[:3] = self.task.force_n * T[:3, 2]
        tau = self.robot.gravity_torques(q) + J.T @ F
        ratio = float(np.max(np.abs(tau) / self.robot.limits.tau_max))
        return T, J, manipulability_single(J), ratio

    def other_solutions(
        self, ev: Evaluation, path: int, i: int, n_starts: int, rng: np.random.Generator
    ):
        """Solutions of waypoint ``i`` of a non-continuous ``path`` from other starts.

        Yields every IK result (successful or not) from up to ``n_starts`` configurations of
        the start table drawn by ``rng``: a 7-joint arm reaches one pose with many elbow
        positions, and the start decides which one the IK settles on. For callers that need
        a solution the IK's own start did not give (one clear of another arm).
        """
        if self.task.continuous:
            raise LayupError("other solutions are only for waypoints reached on their own")
        target = self.targets(ev.placement, path)[i]
        ik = self._ik(ev.placement, path)
        for j in rng.choice(len(self._table_q), size=min(n_starts, len(self._table_q)),
                            replace=False):  # fmt: skip
            yield ik.solve(target, self._table_q[j].copy())

    def with_configurations(
        self, ev: Evaluation, changes: dict[tuple[int, int], np.ndarray]
    ) -> Evaluation:
        """``ev`` with the configurations of some waypoints replaced (non-continuous tasks).

        ``changes`` maps ``(path, waypoint)`` to a configuration the IK solved there under
        every constraint; the manipulability and torque figures are recomputed.
        """
        task = self.task
        if task.continuous:
            raise LayupError("configurations are only replaced for waypoints reached on their own")
        q_paths = [np.array(Q) for Q in ev.q]
        for (k, i), q in changes.items():
            q_paths[k][i] = q
        min_sigma, torque_ratio = np.inf, 0.0
        for k, Q in enumerate(q_paths):
            for i, q in enumerate(Q):
                if np.isnan(q).any():
                    continue
                _, _, sigma, ratio = self._pose_figures(q, task.T_flange_tcp[k][i])
                min_sigma, torque_ratio = min(min_sigma, sigma), max(torque_ratio, ratio)
            Q.setflags(write=False)
        return dataclasses.replace(
            ev,
            q=tuple(q_paths),
            min_manipulability=float(min_sigma) if ev.solved else 0.0,
            max_torque_ratio=torque_ratio,
        )

    def evaluate_warm(self, placement: Placement, planned: Evaluation) -> Evaluation:
        """Solve the task at ``placement`` from the configurations of another evaluation.

        For a base that moved a little relative to the mold (the mold registered off the
        pose a plan assumed): each path keeps the frame variant and TCPs ``planned`` solved
        it with, each waypoint aims at the tilt in its cone that its planned configuration
        had and starts from that configuration (a stroke's: shifted by the change its
        predecessor needed). Every constraint of :meth:`evaluate` holds where it succeeds;
        nothing else is tried (a grasp location that fails from its planned configuration is
        solved once more from the start table), a stroke stops at its first failed
        waypoint, and every path is tried, so that ``failures`` names each that fails.

        Args:
            placement: the new base pose.
            planned: a verified evaluation of this task (its placement, configurations,
                variants and TCPs).

        Returns:
            The evaluation at ``placement``; ``verified`` only if every waypoint was solved.
        """
        t0 = time.perf_counter()
        task = self.task
        n = len(task.T_mold_waypoints)
        if len(planned.q) != n or len(planned.T_flange_tcp) != n:
            raise LayupError(
                f"{task.name}: the planned evaluation has {len(planned.q)} paths, the task {n}"
            )
        variants = planned.variants or (0,) * n
        T_rm = placement.T_robot_mold
        T_old = planned.placement.T_mold_robot
        failures: list[Failure] = []
        q_paths: list[np.ndarray] = []
        tally = _Tally()
        for k in range(n):
            alt = variants[k] in (1, 3)
            T_wp = (task.alternatives[0] if alt else task.T_mold_waypoints)[k]
            P = np.asarray(planned.q[k], dtype=float)
            tcps = np.asarray(planned.T_flange_tcp[k])
            if P.shape != (len(T_wp), N_JOINTS) or len(tcps) != len(T_wp):
                raise LayupError(f"{task.name}: path {k} does not match the planned evaluation")
            # The tilt in the cone each planned configuration held (about the frame's y).
            T_tcp = np.einsum("ij,njk,nkl->nil", T_old, self.robot.fk_batch(P), tcps)
            R = np.einsum("nji,njk->nik", T_wp[:, :3, :3], T_tcp[:, :3, :3])
            tilt = np.clip(np.arctan2(R[:, 0, 2], R[:, 2, 2]), -task.cone_rad, task.cone_rad)
            targets = [
                IkTarget(T_rm @ T, tcp, task.cone_rad, float(a))
                for T, tcp, a in zip(T_wp, tcps, tilt, strict=True)
            ]
            ik = self._ik(placement, k)
            Q = np.full((len(targets), N_JOINTS), np.nan)
            q_paths.append(Q)
            results = []
            if task.continuous:
                twists, dts = path_twists(targets, task.speed_mps)
                q_prev = None
                for i, t in enumerate(targets):
                    if q_prev is None:
                        r = self._near(ik, t, P[i], twists[i])
                    else:
                        guess = P[i] + (q_prev - P[i - 1])
                        dt = dts[i] if dts[i] > 0.0 else None
                        r = ik.solve(t, guess, q_prev=q_prev, twist=twists[i],
                                     transition_time_s=dt)  # fmt: skip
                    results.append(r)
                    if not r.success:
                        break
                    q_prev = r.q
            else:
                twists = dts = None
                for i, t in enumerate(targets):
                    r = self._near(ik, t, P[i])
                    if not r.success:
                        q0 = self.start_guess(t.T_base_target @ invert(t.T_flange_tcp))
                        r2 = ik.solve(t, q0)
                        r = r2 if r2.success else r
                    results.append(r)
            self._tally(tally, k, results, targets, twists, dts, Q, failures)
        for Q in q_paths:
            Q.setflags(write=False)
        total = task.n_waypoints
        return Evaluation(
            placement=placement,
            verified=not failures and tally.solved == total,
            solved=tally.solved,
            waypoints=total,
            failures=tuple(failures),
            q=tuple(q_paths),
            min_manipulability=float(tally.min_sigma) if tally.solved else 0.0,
            max_joint_speed_ratio=tally.speed_ratio,
            max_torque_ratio=tally.torque_ratio,
            time_s=time.perf_counter() - t0,
            variants=tuple(variants),
            T_flange_tcp=tuple(np.asarray(T) for T in planned.T_flange_tcp),
        )

    @staticmethod
    def _near(ik: ConstrainedIk, target: IkTarget, q: np.ndarray, twist=None):
        """A waypoint solved on the branch of ``q``, else from ``q`` on any branch.

        With ``q`` as the previous configuration the continuity constraint keeps the arm on
        its branch and the restarts near it; a cold solve restarts anywhere.
        """
        r = ik.solve(target, q, q_prev=q, twist=twist)
        return r if r.success else ik.solve(target, q, twist=twist)

    def _unjam(self, placement: Placement, k: int, targets: list[IkTarget], res):
        """Retry a stroke that failed with a joint on a limit from a flipped start.

        Joints 1, 3, 5 and 7 turn 340-350 deg: a stroke whose roll or swing drifts into one
        of their limits has nowhere to go on that branch, while the same first waypoint with
        that joint half a turn away (a shoulder, elbow or wrist flip of the solved start) has
        room for the whole stroke. At most two flips; the attempt that solves most is kept.
        """
        if res.success or not res.results or not res.results[0].success:
            return res
        lim = self.robot.limits
        flips = unjamming_flips(res.results[-1].q, res.results[0].q, lim.q_min, lim.q_max)
        for q1 in flips[:2]:
            res2 = solve_path(self._ik(placement, k), targets, q1, self.task.speed_mps, 1)
            if res2.success:
                return res2
            if _solved(res2) > _solved(res):
                res = res2
        return res

    def _tally(
        self,
        tally: _Tally,
        k: int,
        results,
        targets: list[IkTarget],
        twists: np.ndarray | None,
        dts: np.ndarray | None,
        Q: np.ndarray,
        failures: list[Failure],
        solved_poses: list[tuple[np.ndarray, np.ndarray]] | None = None,
        report_failure: Callable[[], None] | None = None,
    ) -> None:
        """Count the IK results of path ``k``: configurations into ``Q``, figures, failures.

        ``twists`` and ``dts`` (continuous paths) add the joint speed figures; solved flange
        poses go to ``solved_poses`` (start guesses of later paths), failed waypoints of a
        continuous path to ``report_failure`` too.
        """
        task = self.task
        lim = self.robot.limits
        q_prev = None
        for i, r in enumerate(results):
            if r.success:
                Q[i] = r.q
                tally.solved += 1
                T, J, sigma, ratio = self._pose_figures(r.q, targets[i].T_flange_tcp)
                tally.min_sigma = min(tally.min_sigma, sigma)
                tally.torque_ratio = max(tally.torque_ratio, ratio)
                if solved_poses is not None and (i == 0 or not task.continuous):
                    solved_poses.append((T @ invert(targets[i].T_flange_tcp), r.q))
                if twists is not None:
                    qd = pinv_apply(J, twists[i])
                    tally.speed_ratio = max(
                        tally.speed_ratio, float(np.max(np.abs(qd) / lim.qd_max))
                    )
                    if q_prev is not None and dts[i] > 0.0:
                        need = np.abs(r.q - q_prev) / (lim.qd_max * dts[i])
                        tally.speed_ratio = max(tally.speed_ratio, float(need.max()))
            else:
                v = r.violations[0]
                failures.append(Failure(k, i, v.constraint.value, v.detail, v.amount))
                if task.continuous and report_failure is not None:
                    report_failure()
            q_prev = r.q

    def evaluate(
        self,
        placement: Placement,
        paths: Sequence[int] | None = None,
        abort: Callable[[], bool] | None = None,
        failures_so_far: Callable[[], int] | None = None,
        report_failure: Callable[[], None] | None = None,
    ) -> Evaluation:
        """Solve the task's waypoints (all paths, or those listed) at ``placement``.

        Args:
            placement: the base pose.
            paths: indices of the paths to solve (default all).
            abort: polled between paths; True stops the evaluation (another process found
                the sample failed).
            failures_so_far: failures already counted for this sample elsewhere.
            report_failure: called once per failed waypoint (to share the count).

        Returns:
            The evaluation; ``verified`` only if every listed waypoint was solved.
        """
        t0 = time.perf_counter()
        task = self.task
        idx = range(len(task.T_mold_waypoints)) if paths is None else paths
        failures: list[Failure] = []
        q_paths: list[np.ndarray] = []
        total = 0
        tally = _Tally()
        stopped = False
        solved_poses: list[tuple[np.ndarray, np.ndarray]] = []
        variants: list[int] = []
        tcps_used: list[np.ndarray] = []
        for k in idx:
            targets = self.targets(placement, k)
            total += len(targets)
            Q = np.full((len(targets), N_JOINTS), np.nan)
            q_paths.append(Q)
            variants.append(0)
            tcps_used.append(np.array(task.T_flange_tcp[k]))
            if stopped:
                continue
            if abort is not None and abort():
                stopped = True
                continue
            ik = self._ik(placement, k)
            budget = self.max_failures - len(failures)
            if failures_so_far is not None:
                budget = self.max_failures - max(len(failures), failures_so_far())
            if budget <= 0:
                stopped = True
                continue
            if task.continuous:
                t = targets[0]
                q0 = self.start_guess(t.T_base_target @ invert(t.T_flange_tcp), solved_poses)
                # Each attempt at a stroke stops at its first failed waypoint: the stroke is
                # retried or counted failed then, and the rest of it would only cost time.
                res = solve_path(ik, targets, q0, task.speed_mps, max_failures=1)
                res = self._unjam(placement, k, targets, res)
                # A failed stroke is retried before it counts: with TCPs assigned for this
                # placement (the map tells which orientations it reaches), then with the
                # roller turned half a turn about the pressing direction (another branch of
                # the arm). Retrying the same frames from another start rescued nothing.
                retries = [(2, lambda k=k: self.guided_targets(placement, k), None)]
                if task.alternatives is not None:
                    retries.append((1, lambda k=k: self.targets(placement, k, True), None))
                    if self.retry_alternative_guided:
                        retries.append(
                            (3, lambda k=k: self.guided_targets(placement, k, True), None)
                        )
                for variant, make, avoid in retries:
                    if res.success:
                        break
                    tg = make()
                    if tg is None:
                        continue
                    t = tg[0]
                    T_f = t.T_base_aim @ invert(t.T_flange_tcp)
                    q1 = self.start_guess(T_f, other_than=avoid)
                    res2 = solve_path(self._ik(placement, k), tg, q1, task.speed_mps, 1)
                    res2 = self._unjam(placement, k, tg, res2)
                    if res2.success or _solved(res2) > _solved(res):
                        res, targets = res2, tg
                        variants[-1] = variant
                        tcps_used[-1] = np.array([t.T_flange_tcp for t in tg])
                results = res.results
                twists, dts = path_twists(targets, task.speed_mps)
            else:
                results = []
                for t in targets:
                    q0 = self.start_guess(t.T_base_target @ invert(t.T_flange_tcp), solved_poses)
                    r = ik.solve(t, q0)
                    results.append(r)
                    if not r.success:
                        budget -= 1
                        if report_failure is not None:
                            report_failure()
                        if budget <= 0:
                            break
                twists = dts = None
            self._tally(tally, k, results, targets, twists, dts, Q, failures, solved_poses,
                        report_failure)  # fmt: skip
            if len(failures) >= self.max_failures:
                stopped = True
        verified = not failures and not stopped and tally.solved == total
        for Q in q_paths:
            Q.setflags(write=False)
        return Evaluation(
            placement=placement,
            verified=verified,
            solved=tally.solved,
            waypoints=total,
            failures=tuple(failures),
            q=tuple(q_paths),
            min_manipulability=float(tally.min_sigma) if tally.solved else 0.0,
            max_joint_speed_ratio=tally.speed_ratio,
            max_torque_ratio=tally.torque_ratio,
            time_s=time.perf_counter() - t0,
            variants=tuple(variants),
            T_flange_tcp=tuple(tcps_used),
        )
