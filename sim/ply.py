"""The ply in the emulated cell: the planner's particle model driven by what the tools do.

Roller tacks, fingers hold, the air jet releases, the rest settles; never in PyBullet's solver.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from plans.drape.particles import PlyModel
from plans.drape.solver import ContactPenalty, DrapeSolver, SolveOptions, SolveResult
from plans.material import Material


@dataclass(frozen=True)
class MaterialMismatch:
    """How the emulated ply differs from the planned one (1.0 everywhere: no difference).

    Attributes:
        stiffness_scale: Factor on the link spring constant and the shear energy.
        bending_scale: Factor on the bending energy.
        tack_scale: Factor on the tack: the roller force needed to tack a node is divided by it.
    """

    stiffness_scale: float = 1.0
    bending_scale: float = 1.0
    tack_scale: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be positive, got {v}")

    def apply(self, material: Material) -> Material:
        """The emulated material."""
        return dataclasses.replace(
            material,
            spring_k_n_m=material.spring_k_n_m * self.stiffness_scale,
            shear_energy_scale_j=material.shear_energy_scale_j * self.stiffness_scale,
            bend_energy_scale_j=material.bend_energy_scale_j * self.bending_scale,
        )


@dataclass(frozen=True)
class RollerState:
    """What the ply needs to know about a roller: its axle pose, size and pressing force."""

    T_world_axle: np.ndarray
    radius_m: float
    width_m: float
    normal_force_n: float


@dataclass
class _Hold:
    nodes: np.ndarray  # (k, 2) grid indices
    offsets_tcp: np.ndarray  # (k, 3) positions in the TCP frame at the grasp


@dataclass
class _Gap:
    """A ply edge lying between open fingers: it slides along them, the fingers confine it.

    ``line`` is the boundary row or column the edge belongs to, in order; ``s`` the edge's
    parameter (node index along ``line``, fractional) that lies between the fingers.
    """

    line: np.ndarray  # (m, 2) grid indices
    s: float
    nodes: np.ndarray  # (2, 2) the two line nodes held last, straddling s


class PlySettler:
    """The ply's solver and its warm start: settles the free nodes for given fixed ones.

    Runs in the world's process or in the ply worker (``sim.ply_worker``); the same
    sequence of calls gives the same positions in either.

    Args:
        rows, cols, link_m: The particle grid.
        material: The emulated material.
        distance: The mold's distance field (mold frame) to keep free nodes off it, or None.
        max_iter, accept_force_n, gtol_rel: As for :class:`EmulatedPly`.
    """

    def __init__(
        self,
        rows: int,
        cols: int,
        link_m: float,
        material: Material,
        distance: object | None,
        max_iter: int,
        accept_force_n: float,
        gtol_rel: float,
    ) -> None:
        self.model = PlyModel(rows, cols, link_m, material)
        contact = ContactPenalty(distance) if distance is not None else None
        self.solver = DrapeSolver(
            self.model, SolveOptions(max_iter=max_iter, gtol_rel=gtol_rel, contact=contact)
        )
        self.accept_force_n = float(accept_force_n)
        self.last_result = None

    def settle(self, fixed: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Positions (rows, cols, 3) in equilibrium with ``fixed`` nodes at ``targets``."""
        warm = None
        if self.last_result is not None:
            # Start from the last state with the fixed nodes already at their new places: the
            # solver's first-order predictor (used when handed its own last result) was seen to
            # start a held-corner lift ~4 kN out of balance, which 8 steps do not recover.
            warm = np.array(self.last_result.positions)
            warm[fixed] = targets[fixed]
        # The first solve starts cold and needs the full Newton budget.
        budget = None if warm is not None else 60
        res = self.solver.solve(fixed, targets, warm=warm, max_iter=budget)
        if not res.converged and res.grad_norm_n > self.accept_force_n:
            # A large move of the held nodes can leave the few warm Newton steps far from
            # equilibrium; finish the solve now rather than show a stretched ply for updates.
            res = self.solver.solve(fixed, targets, warm=res, max_iter=60)
        self.last_result = res
        return np.array(res.positions)


class _InProcess:
    """Settles in the calling process: a solve is done when submitted."""

    def __init__(self, settler: PlySettler) -> None:
        self.settler = settler
        self._out: np.ndarray | None = None

    @property
    def pending(self) -> bool:
        return self._out is not None

    def submit(self, fixed: np.ndarray, targets: np.ndarray) -> None:
        self._out = self.settler.settle(fixed, targets)

    def busy(self) -> bool:
        return False

    def poll(self) -> None:
        pass

    def result(self) -> np.ndarray:
        out, self._out = self._out, None
        return out

    def close(self) -> None:
        pass


class EmulatedPly:
    """The ply's particles in the mold frame, updated at the world's ply rate.

    Args:
        draped_mold: The fully draped net in the mold frame, (rows, cols, 3), m.
        link_m: Mesh link length, m.
        material: The planned material.
        mismatch: How the emulated material differs from it.
        initially_tacked: Nodes already tacked at the start, (rows, cols) bool.
        grasp_pairs: Node pairs a gripper can take, (g, 2, 2) grid indices; nearest nodes if None.
        distance: The mold's distance field (mold frame) to keep free nodes off it, or None.
        tack_force_n: Roller force above which nodes under it tack (before the tack scale), N.
        tack_band_m: How far outside the roller's surface a node still counts as under it, m.
        reach_m: Largest distance from the fingers' TCP to a node the fingers can take, m;
            also how far open fingers may move off an edge before it is out of their gap.
        gap_half_m: Half the open fingers' gap (the TCP frame's y, the closing axis), m.
        gap_depth_m: Depth of the gap from the fingertips (the TCP) to the palm, m.
        jaw_half_width_m: Half the fingers' width along the jaw (the TCP's x), m: an edge's
            end node this close to the jaw's mid-plane is still between them.
        max_iter: Newton steps per update (warm-started, so a handful suffices).
        accept_force_n: Largest residual force on a particle accepted from an unfinished update,
            N; above it the update solves on with a full Newton budget. 0.05 N stretches a link
            by some 25 um at the default 2000 N/m: invisible, where a failed start is metres.
        gtol_rel: An update has converged when no free particle feels more than this many
            particle weights (the planner's default is 1e-4). At 1 % of its weight a particle
            is where the planner's tolerance puts it to within a micrometre (measured over the
            updates of `layup bench sim` on mold D), and an update needs 2-3 Newton steps
            where the planner's tolerance spent the whole warm budget of 8 (about 10 ms less
            per update).
        worker: Settle in a child process (``sim.ply_worker.PlyWorker``): an update hands
            the new boundary conditions to it and returns, and the positions are collected
            when they are next read. Reads see what they would see settled in process.
    """

    def __init__(
        self,
        draped_mold: np.ndarray,
        link_m: float,
        material: Material | None = None,
        mismatch: MaterialMismatch | None = None,
        initially_tacked: np.ndarray | None = None,
        grasp_pairs: np.ndarray | None = None,
        distance: object | None = None,
        tack_force_n: float = 5.0,
        tack_band_m: float = 0.004,
        reach_m: float = 0.025,
        gap_half_m: float = 0.020,
        gap_depth_m: float = 0.050,
        jaw_half_width_m: float = 0.010,
        max_iter: int = 8,
        accept_force_n: float = 0.05,
        gtol_rel: float = 1e-2,
        worker: bool = False,
    ) -> None:
        self.draped = np.array(draped_mold, dtype=float)
        self._draped_flat = self.draped.reshape(-1, 3)
        rows, cols, _ = self.draped.shape
        self.mismatch = mismatch or MaterialMismatch()
        self.material = self.mismatch.apply(material or Material())
        self.model = PlyModel(rows, cols, link_m, self.material)
        args = (rows, cols, link_m, self.material, distance, max_iter, accept_force_n, gtol_rel)
        if worker:
            from sim.ply_worker import PlyWorker

            self._settle: _InProcess | PlyWorker = PlyWorker(args)
        else:
            self._settle = _InProcess(PlySettler(*args))
        self.tack_force_n = float(tack_force_n) / self.mismatch.tack_scale
        self.tack_band_m, self.reach_m = float(tack_band_m), float(reach_m)
        self.gap_half_m, self.gap_depth_m = float(gap_half_m), float(gap_depth_m)
        self.jaw_half_width_m = float(jaw_half_width_m)
        self.grasp_pairs = None if grasp_pairs is None else np.asarray(grasp_pairs, dtype=int)
        self.tacked = np.zeros((rows, cols), bool)
        if initially_tacked is not None:
            self.tacked |= np.asarray(initially_tacked, bool)
        #: Nodes standing off the mold in a wrinkle, fixed at their bumped places until a
        #: roller tacks them; ``bridged`` ones the roller cannot tack yet (the fault holds).
        self.wrinkled = np.zeros((rows, cols), bool)
        self.bridged = np.zeros((rows, cols), bool)
        self._wrinkle_targets = self.draped.copy()
        self._normals = _grid_normals(self.draped)
        self.holds: dict[str, _Hold] = {}
        self.stuck: dict[str, _Hold] = {}
        #: Edges lying between open fingers after the air jet (see :meth:`air_jet`).
        self.gaps: dict[str, _Gap] = {}
        self._positions = self.draped.copy()
        self.updates = 0
        self._solve(None, {})

    @property
    def positions(self) -> np.ndarray:
        """Node positions in the mold frame, (rows, cols, 3), m (the latest update's)."""
        if self._settle.pending:
            self._positions = self._settle.result()
        return self._positions

    @positions.setter
    def positions(self, value: np.ndarray) -> None:
        if self._settle.pending:
            self._settle.result()
        self._positions = np.asarray(value, dtype=float)

    @property
    def settling(self) -> bool:
        """Whether the ply worker is still settling an update (never, in process)."""
        return self._settle.busy()

    @property
    def last_result(self) -> SolveResult | None:
        """The last solve's result when settling in process (None in the worker's case)."""
        s = self._settle
        return s.settler.last_result if isinstance(s, _InProcess) else None

    def worker_time(self) -> tuple[float, int, float] | None:
        """``(wall_s, solves, cpu_s)`` of the ply worker's solves collected so far.

        None when settling in process.
        """
        s = self._settle
        if isinstance(s, _InProcess):
            return None
        return s.solve_time_s, s.solves, s.solve_cpu_s

    def close(self) -> None:
        """Stop the ply worker, if any (idempotent)."""
        self._settle.close()

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape (rows, cols)."""
        return self.model.shape

    @property
    def conformed(self) -> np.ndarray:
        """Nodes laid on the mold, (rows, cols) bool: tacked, or pressed into a wrinkle."""
        return self.tacked | self.wrinkled

    # -- what the tools do ----------------------------------------------------------------

    def tack_under(self, roller: RollerState, T_world_mold: np.ndarray) -> int:
        """Tack the nodes under a roller pressing hard enough; return how many were added."""
        if roller.normal_force_n < self.tack_force_n:
            return 0
        # The axle frame's inverse as a rigid transform (R^T, -R^T t): no general inverse.
        R, t = roller.T_world_axle[:3, :3], roller.T_world_axle[:3, 3]
        R_axle_mold = R.T @ T_world_mold[:3, :3]
        t_axle_mold = R.T @ (T_world_mold[:3, 3] - t)
        p = self._draped_flat @ R_axle_mold.T + t_axle_mold
        radial = np.hypot(p[:, 0], p[:, 2])
        under = (np.abs(p[:, 1]) <= 0.5 * roller.width_m) & (
            radial <= roller.radius_m + self.tack_band_m
        )
        under = under.reshape(self.shape) & ~self.tacked & ~self.bridged
        under &= ~self._attached()
        self.tacked |= under
        # A wrinkle rolled flat once its fault is over is tacked at the mold like the rest.
        self.wrinkled &= ~self.tacked
        return int(under.sum())

    def _attached(self) -> np.ndarray:
        """Nodes held by or stuck to fingers, (rows, cols) bool."""
        out = np.zeros(self.shape, bool)
        for hold in [*self.holds.values(), *self.stuck.values(), *self.gaps.values()]:
            out[hold.nodes[:, 0], hold.nodes[:, 1]] = True
        return out

    def wrinkle(
        self,
        roller: RollerState,
        T_world_mold: np.ndarray,
        height_m: float,
        length_m: float,
        velocity_world: np.ndarray | None = None,
        min_speed_mps: float = 1e-3,
    ) -> np.ndarray:
        """Bunch the ply up in a strip just ahead of a roller (a wrinkle); return its nodes.

        The rolling direction is the roller's velocity in the surface (across its axle) when
        it moves faster than ``min_speed_mps``, else the axle frame's x in the surface (the
        tool paths' direction of travel). The strip runs across the roller's width and
        ``length_m`` along that direction, from one link before the first node ahead of the
        contact line that is free (not tacked, held or wrinkled already), so that a strip
        already rolled flat moves on to the nearest free one; never behind the contact line.
        Its free nodes stand off the mold along the surface normal by a raised-cosine bump
        ``1 - cos(2 pi u)`` (``u`` from 0 to 1 across the strip) scaled so that the highest
        node stands ``height_m`` off, fixed there when the ply settles, and the roller
        bridges them (cannot tack them) until :meth:`end_wrinkle`.

        Args:
            roller: The roller's axle pose and size (its force does not matter here).
            T_world_mold: The mold's pose, 4x4.
            height_m: Peak of the bump, m.
            length_m: Length of the strip along the rolling direction, m.
            velocity_world: The axle's velocity, world frame, m/s (None: not moving).
            min_speed_mps: Slowest motion that sets the rolling direction, m/s.

        Returns:
            The nodes wrinkled, (rows, cols) bool; none when nothing ahead is free.
        """
        R_mold_world = T_world_mold[:3, :3].T
        R_mold_axle = R_mold_world @ roller.T_world_axle[:3, :3]
        axle = R_mold_world @ (roller.T_world_axle[:3, 3] - T_world_mold[:3, 3])
        flat = self._draped_flat
        n = self._normals.reshape(-1, 3)[int(np.argmin(np.linalg.norm(flat - axle, axis=1)))]
        a = _unit(R_mold_axle[:, 1] - (R_mold_axle[:, 1] @ n) * n)
        none = np.zeros(self.shape, bool)
        if a is None:
            return none  # the axle stands on the surface: no rolling direction
        d = None
        if velocity_world is not None:
            v = R_mold_world @ np.asarray(velocity_world, float)
            v = v - (v @ n) * n - (v @ a) * a
            if np.linalg.norm(v) > min_speed_mps:
                d = v / np.linalg.norm(v)
        if d is None:
            d = np.cross(n, a)
            if d @ R_mold_axle[:, 0] < 0:
                d = -d
        rel = flat - (axle - roller.radius_m * n)  # from the contact line
        s, w, h = rel @ d, rel @ a, rel @ n
        # Ahead of the contact line, within the roller's width, near the tangent plane (not
        # the ply on a far side of the mold).
        lane = (s >= 0) & (np.abs(w) <= 0.5 * roller.width_m) & (np.abs(h) <= s + self.tack_band_m)
        free = ~(self.tacked | self.wrinkled | self._attached()).reshape(-1)
        candidates = lane & free
        if not candidates.any():
            return none
        s0 = max(0.0, float(s[candidates].min()) - self.model.link_m)
        strip = candidates & (s >= s0) & (s <= s0 + length_m)
        u = (s[strip] - s0) / length_m
        bump = 1.0 - np.cos(2.0 * np.pi * u)
        # A strip is only a few links long: scaled so that its highest node stands height_m
        # off (unscaled, the 15 mm grid under a 40 mm bump peaks at 85-90 % of it).
        lift = height_m * bump / max(float(bump.max()), 1e-12)
        targets = self._wrinkle_targets.reshape(-1, 3)
        targets[strip] = flat[strip] + lift[:, None] * self._normals.reshape(-1, 3)[strip]
        strip = strip.reshape(self.shape)
        self.wrinkled |= strip
        self.bridged |= strip
        return strip

    def end_wrinkle(self, nodes: np.ndarray) -> None:
        """Let a roller tack wrinkled ``nodes`` (rows, cols) again; they stay up till it does."""
        self.bridged &= ~np.asarray(nodes, bool)

    def grasp(self, name: str, T_world_tcp: np.ndarray, T_world_mold: np.ndarray) -> int:
        """Close the fingers; return the number of nodes they hold.

        They take the edge lying in their gap (an edge slid along them), else the planned grasp
        point nearest them within :attr:`reach_m`, else the nearest two free nodes within it.
        """
        p_world = self.positions.reshape(-1, 3) @ T_world_mold[:3, :3].T + T_world_mold[:3, 3]
        tcp = T_world_tcp[:3, 3]
        d = np.linalg.norm(p_world - tcp, axis=1).reshape(self.shape)
        free = ~(self.tacked | self.wrinkled)
        nodes = None
        gap = self.gaps.get(name)
        if gap is not None and free[gap.nodes[:, 0], gap.nodes[:, 1]].all():
            # An edge lying in the open fingers' gap is what they close on.
            nodes = gap.nodes.copy()
        elif self.grasp_pairs is not None:
            pairs = self.grasp_pairs
            ok = free[pairs[:, :, 0], pairs[:, :, 1]].all(axis=1)
            dist = d[pairs[:, :, 0], pairs[:, :, 1]].max(axis=1)
            dist[~ok] = np.inf
            best = int(np.argmin(dist))
            if dist[best] <= self.reach_m:
                nodes = pairs[best]
        if nodes is None:
            # No planned grasp point between the fingers: they pinch whatever ply is there.
            flat = np.where(free, d, np.inf).reshape(-1)
            order = np.argsort(flat)[:2]
            order = order[flat[order] <= self.reach_m]
            if order.size == 0:
                return 0
            nodes = np.column_stack(np.unravel_index(order, self.shape))
        T_tcp_world = np.linalg.inv(T_world_tcp)
        pw = p_world.reshape(*self.shape, 3)[nodes[:, 0], nodes[:, 1]]
        offsets = pw @ T_tcp_world[:3, :3].T + T_tcp_world[:3, 3]
        self.stuck.pop(name, None)
        self.gaps.pop(name, None)
        self.holds[name] = _Hold(nodes, offsets)
        return len(nodes)

    def present(self, name: str, nodes: np.ndarray, p_mold: np.ndarray) -> None:
        """Hold ``nodes`` (k, 2) at ``p_mold`` (k, 3) by hand for gripper ``name``.

        The operator loading a ply holds its edges between the open fingers; the hold is
        named ``hand:<gripper>`` and its pose is the mold frame (see :meth:`take_from_hand`).
        """
        nodes = np.asarray(nodes, int).reshape(-1, 2)
        self.holds[f"hand:{name}"] = _Hold(nodes, np.asarray(p_mold, float).reshape(-1, 3))

    def take_from_hand(self, name: str) -> None:
        """The fingers of ``name`` took what the operator held for them: the hand lets go."""
        self.holds.pop(f"hand:{name}", None)

    def open_fingers(self, name: str) -> None:
        """Open the fingers: the tacky ply stays stuck to them until the air jet blows it off."""
        hold = self.holds.pop(name, None)
        if hold is not None:
            self.stuck[name] = hold

    def air_jet(self, name: str) -> int:
        """Blow the nodes stuck to opened fingers off them; return how many were released.

        Released from the finger faces, an edge still lies in the open fingers' gap: it
        slides along them as the gripper moves along it and leaves when the gripper backs
        away (:meth:`_gap_targets`). That is how the paper regrasps (Sec. 6.3: open, slide
        along the edge to the next grasp point, close).
        """
        hold = self.stuck.pop(name, None)
        if hold is None:
            return 0
        line = self._edge_line(hold.nodes)
        if line is not None:
            idx = [int(np.flatnonzero((line == n).all(axis=1))[0]) for n in hold.nodes]
            self.gaps[name] = _Gap(line, 0.5 * (min(idx) + max(idx)), hold.nodes.copy())
        return len(hold.nodes)

    def _edge_line(self, nodes: np.ndarray) -> np.ndarray | None:
        """The boundary row or column holding all ``nodes`` (k, 2), in order; None if none."""
        rows, cols = self.shape
        r, c = nodes[:, 0], nodes[:, 1]
        if (r == r[0]).all() and r[0] in (0, rows - 1):
            return np.column_stack([np.full(cols, r[0]), np.arange(cols)])
        if (c == c[0]).all() and c[0] in (0, cols - 1):
            return np.column_stack([np.arange(rows), np.full(rows, c[0])])
        return None

    def release(self, name: str) -> int:
        """Drop whatever the fingers hold or carry (a grasp slip); return the node count."""
        n = 0
        for d in (self.holds, self.stuck, self.gaps):
            hold = d.pop(name, None)
            n += 0 if hold is None else len(hold.nodes)
        return n

    def held_nodes(self, name: str) -> np.ndarray:
        """Grid indices (k, 2) of the nodes attached to gripper ``name`` (held or stuck)."""
        hold = self.holds.get(name) or self.stuck.get(name)
        return np.zeros((0, 2), int) if hold is None else hold.nodes.copy()

    def _gap_targets(
        self, gap: _Gap, T_mold_tcp: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Where open fingers at ``T_mold_tcp`` put the edge in their gap: (nodes, targets).

        The fingers are frictionless along their jaw (the TCP's x): the edge point between
        them is where the edge, as it lies now, crosses the jaw's mid-plane, the crossing
        nearest the last one (so the point slides along the edge as the gripper does).
        Across the jaw they confine it: a point outside the gap (``|y|`` over half the
        opening) or beyond the palm is pushed back in, the two line nodes round it moved
        together. Nothing pulls it out of the open front: a gripper that backs away leaves
        the edge where it lies, and once the crossing is more than :attr:`reach_m` in front
        of the fingertips (or the jaw has slid off the edge's end) the gap holds nothing:
        None.
        """
        p = self.positions[gap.line[:, 0], gap.line[:, 1]]
        R, t = T_mold_tcp[:3, :3], T_mold_tcp[:3, 3]
        local = (p - t) @ R  # the line in the TCP frame
        x = local[:, 0]
        cross = np.flatnonzero(np.sign(x[:-1]) != np.sign(x[1:]))
        s_all = cross + x[cross] / (x[cross] - x[cross + 1])
        # The edge's end nodes still lie between the fingers within half the jaw's width.
        ends = [e for e in (0, len(x) - 1) if abs(x[e]) <= self.jaw_half_width_m]
        s_all = np.concatenate([s_all, np.array(ends, float)])
        if s_all.size == 0:
            return None
        j = int(np.argmin(np.abs(s_all - gap.s)))
        if abs(s_all[j] - gap.s) > 2.0:
            return None  # no crossing near the last: the jaw is past the edge's end
        i = int(min(np.floor(s_all[j]), len(x) - 2))
        fi = float(s_all[j] - i)
        point = (1.0 - fi) * local[i] + fi * local[i + 1]
        if point[2] > self.reach_m:
            return None  # in front of the fingertips by more than they take: out of the gap
        want = point.copy()
        want[1] = np.clip(point[1], -self.gap_half_m, self.gap_half_m)
        want[2] = max(point[2], -self.gap_depth_m)
        shift = R @ (want - point)
        gap.s = float(s_all[j])
        gap.nodes = gap.line[[i, i + 1]]
        return gap.nodes, p[[i, i + 1]] + shift

    # -- settling -----------------------------------------------------------------------------

    def update(self, T_world_mold: np.ndarray, tcp_poses: dict[str, np.ndarray]) -> None:
        """Settle the free nodes for the present tacks and finger poses (world frame)."""
        self._solve(T_world_mold, tcp_poses)
        self.updates += 1

    def _solve(self, T_world_mold: np.ndarray | None, tcp_poses: dict[str, np.ndarray]) -> None:
        fixed = self.tacked | self.wrinkled
        # Only the fixed entries count; the free ones are the solver's to find.
        targets = self.draped.copy()
        targets[self.wrinkled] = self._wrinkle_targets[self.wrinkled]
        if T_world_mold is not None:
            T_mold_world = np.linalg.inv(T_world_mold)
            for name, hold in list(self.holds.items()) + list(self.stuck.items()):
                T = tcp_poses.get(name)
                if T is None:
                    continue
                T_mold_tcp = T_mold_world @ T
                p = hold.offsets_tcp @ T_mold_tcp[:3, :3].T + T_mold_tcp[:3, 3]
                fixed[hold.nodes[:, 0], hold.nodes[:, 1]] = True
                targets[hold.nodes[:, 0], hold.nodes[:, 1]] = p
            for name, gap in list(self.gaps.items()):
                T = tcp_poses.get(name)
                if T is None:
                    continue
                got = self._gap_targets(gap, T_mold_world @ T)
                if got is None:
                    del self.gaps[name]  # the edge is out of the gap: it hangs free
                    continue
                nodes, p = got
                free = ~fixed[nodes[:, 0], nodes[:, 1]]
                fixed[nodes[free, 0], nodes[free, 1]] = True
                targets[nodes[free, 0], nodes[free, 1]] = p[free]
        if not fixed.any():
            # Nothing holds the ply: it has no equilibrium; leave it where it is.
            return
        self._settle.submit(fixed, targets)

    # -- rendering ----------------------------------------------------------------------------

    def positions_world(self, T_world_mold: np.ndarray) -> np.ndarray:
        """Node positions in the world, (rows * cols, 3), m."""
        return self.positions.reshape(-1, 3) @ T_world_mold[:3, :3].T + T_world_mold[:3, 3]

    def faces(self) -> np.ndarray:
        """Triangles of the ply surface, both windings (the renderer culls back faces)."""
        rows, cols = self.shape
        idx = np.arange(rows * cols).reshape(rows, cols)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        tri = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
        return np.concatenate([tri, tri[:, ::-1]])


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


def _grid_normals(nodes: np.ndarray) -> np.ndarray:
    """Unit normals of a draped grid (rows, cols, 3), pointing up (off a height-field mold)."""
    n = np.cross(np.gradient(nodes, axis=0), np.gradient(nodes, axis=1))
    n[n[..., 2] < 0] *= -1.0
    return n / np.linalg.norm(n, axis=-1, keepdims=True)
