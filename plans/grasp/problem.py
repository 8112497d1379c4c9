"""The grasp-planning problem of Sec. 6: stages, grasp locations and the cost of Eq. 3.

Evaluating a stage means solving the partial-drape model with the conformed particles and the
held grasp points fixed and pricing the state (energy and mold contact). This module knows the
cost and the location parametrisation; the search over grasp sequences is in ``search.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from plans.distance import DistanceField
from plans.drape.particles import PlyModel
from plans.drape.result import DrapeResult
from plans.drape.solver import DrapeSolver, SolveOptions, SolveResult
from plans.errors import InfeasibleError, JobError
from plans.expert import GRASP1, GRASP2, ON_LINE
from plans.grasp.approach import JAW_CLEARANCE_M, PLANNING_MARGIN_M, ArmKeepout, JawApproach
from plans.material import Material

ROBOT_NAMES = ("grasp1", "grasp2")
#: The node "let go": the robot holds nothing in this stage and in every later one. Its
#: location is NaN (no location). None, not an integer: it can never index a grasp point.
RELEASE = None
#: Stage cost added per unit of link strain beyond ``GraspSettings.max_link_strain``,
#: relative to that limit: 1 % over the limit costs as much as a stage with every free
#: particle on the mold. A graded penalty, not an infinite one, so a location search that
#: starts on a stretched ply can still walk back into the limit.
STRAIN_PENALTY = 100.0


@dataclass(frozen=True)
class GraspSettings:
    """Weights and discretisation of the grasp search.

    Attributes:
        w_energy, w_collision, w_regrasp: Eq. 3 weights w1, w2, w3; they must sum to 1.
        collision_threshold_m: A free particle nearer the mold than this collides (the uniform
            threshold of Sec. 6.3). Particles of the stage being draped may touch (threshold
            0): the roller is about to press them.
        max_height_m: Highest grasp location above the grasp point's draped position, m.
        step_m: Lattice step of the location search along Y and Z, m.
        y_range_m: Largest forward/back offset of a grasp location, m.
        energy_ref_height_m: Energies are priced in units of the ply's weight times this
            height, so the energy and collision terms are both of order one.
        regrasp_ref_m: Regrasp distances are priced in units of this length.
        slack: The heuristic start puts the gripper at this fraction of the ply's length from
            its nearest held particle, so the flap neither stretches nor lies down.
        max_local_steps: Bound on the steepest-descent moves of one location search.
        probe_fractions: PrioritizeNodes' heights, as fractions of ``max_height_m``. The
            paper probes two heights equally spaced between the mold and the maximum; the
            default adds the maximum itself, the third level of that spacing: on mold C the
            best grasps sit at the maximum height, the two lower probes ranked their grasp
            points 14th to 17th of 18, and the plan cost 3.08 instead of 2.98.
        jaw_check: Only consider locations the open jaw of the gripper can approach without
            touching the mold (:mod:`plans.grasp.approach`, the test the grasping robots'
            placement applies). Off, the search is the paper's, over the whole lattice.
        max_link_strain: Largest strain of a ply link (its length over the mesh link, minus
            one) a grasp may cause. Prepreg barely stretches along its fibres, the mesh's
            links; the spring model prices a stretch only by its energy, so without a bound
            the last stages, where a short flap must reach a location the jaw can approach,
            were held at up to 190 % strain (mold D). A state beyond the bound costs
            ``STRAIN_PENALTY`` per unit of relative excess. Ordinary holds stay below 2 %.
        allow_release: Let a robot let go of the ply (the node :data:`RELEASE`) and hold
            nothing from that stage on, as a technician does once the flap left is too short
            to hold: the last stages' free strip is then priced lying where it falls.
            Off, a robot holds a grasp point in every stage, as in the paper.
    """

    w_energy: float = 0.4
    w_collision: float = 0.4
    w_regrasp: float = 0.2
    collision_threshold_m: float = 0.004
    max_height_m: float = 0.20
    step_m: float = 0.01
    y_range_m: float = 0.25
    energy_ref_height_m: float = 0.1
    regrasp_ref_m: float = 0.1
    slack: float = 0.97
    max_local_steps: int = 60
    probe_fractions: tuple[float, ...] = (1.0 / 3.0, 2.0 / 3.0, 1.0)
    jaw_check: bool = True
    max_link_strain: float = 0.03
    allow_release: bool = True

    def __post_init__(self) -> None:
        w = (self.w_energy, self.w_collision, self.w_regrasp)
        if min(w) < 0 or abs(sum(w) - 1.0) > 1e-9:
            raise JobError(f"grasp weights must be >= 0 and sum to 1; got {w}")
        if not (self.step_m > 0 and self.max_height_m > 0 and self.y_range_m >= 0):
            raise JobError("grasp search needs step_m > 0, max_height_m > 0, y_range_m >= 0")
        if not self.max_link_strain > 0:
            raise JobError(f"max_link_strain must be > 0; got {self.max_link_strain:g}")
        f = self.probe_fractions
        if not f or any(not 0.0 < x <= 1.0 for x in f) or list(f) != sorted(set(f)):
            raise JobError(
                f"probe heights must be increasing fractions of the maximum height in (0, 1]; "
                f"got {f}"
            )


@dataclass(frozen=True)
class StageEval:
    """The priced ply state of one stage under given grasps.

    Attributes:
        cost: Stage term of Eq. 3: ``w1 * U / E_ref * ds + w2 * n_c / n_f``.
        energy_j: ``U``: deformation energy plus the free particles' lift above their draped
            heights (m g h), J.
        n_colliding: Free particles touching the mold (stage beyond the one being draped).
        n_tested: Free particles tested for contact (``n_f``).
        converged: Whether the partial-drape solve converged.
        colliding: Mask of colliding particles ``(rows, cols)``.
        max_strain: Largest link strain of the state (length over mesh link, minus one).
    """

    cost: float
    energy_j: float
    n_colliding: int
    n_tested: int
    converged: bool
    colliding: np.ndarray = field(repr=False)
    max_strain: float = 0.0

    @property
    def colliding_fraction(self) -> float:
        """``n_c / n_f`` (0 when nothing is tested)."""
        return self.n_colliding / self.n_tested if self.n_tested else 0.0


class GraspProblem:
    """Everything needed to price grasp sequences for one draped ply.

    Args:
        result: The fully draped ply with its stages, partition and grasp points.
        field: The mold's distance field.
        material: The ply's material (the partial-drape model's parameters).
        settings: Weights and discretisation.
        solve_options: Partial-drape solver options.
        keepout: Arms placed before the grasping robots (the draping arm); a location is only
            reachable in a stage when the jaw's clear orientation also keeps clear of them
            as they are in that stage. Needs the jaw check.
        sides: Bearings (rad, mold frame, from the ply's centre) of where each grasping robot
            will stand, by robot index; a robot then holds only grasp points on its side of
            the ply (the half-plane facing its bearing). None: anywhere on its partition.

    Raises:
        InfeasibleError: a stage leaves a robot without any grasp point.
    """

    def __init__(
        self,
        result: DrapeResult,
        field: DistanceField,
        material: Material | None = None,
        settings: GraspSettings | None = None,
        solve_options: SolveOptions | None = None,
        keepout: ArmKeepout | None = None,
        sides: dict[int, float] | None = None,
    ):
        self.result = result
        self.field = field
        self.settings = settings if settings is not None else GraspSettings()
        self.nodes = result.drape.nodes
        self.stage = result.expert.stage
        self.partition = result.expert.partition
        self.n_stages = result.expert.n_stages
        self.rows, self.cols = result.drape.shape
        self.link_m = result.drape.link_m
        self.model = PlyModel(self.rows, self.cols, self.link_m, material)
        self.solver = DrapeSolver(self.model, solve_options)
        self.grasp_points = result.expert.grasp_points
        m = self.model
        # The model's own gravity, so that U and its gradient are those of the solved energy.
        self.particle_weight_n = m.particle_weight_n
        self.energy_ref_j = m.particle_weight_n * m.n * self.settings.energy_ref_height_m
        self._frames = np.array([self._frame(g) for g in self.grasp_points]).reshape(-1, 3, 3)
        self.jaw = (
            JawApproach(field, clearance_m=JAW_CLEARANCE_M + PLANNING_MARGIN_M)
            if self.settings.jaw_check
            else None
        )
        if keepout is not None and self.jaw is None:
            raise JobError("a keep-out around other arms needs the jaw check (jaw_check=True)")
        self.keepout = keepout
        self.sides = dict(sides) if sides is not None else None
        centre = self.nodes.reshape(-1, 3)[:, :2].mean(axis=0)
        self._on_side: dict[int, set[int]] = {}
        for r in (GRASP1, GRASP2):
            b = None if self.sides is None else self.sides.get(r)
            u = None if b is None else np.array([math.cos(b), math.sin(b)])
            self._on_side[r] = {
                g.index
                for g in self.grasp_points
                if u is None or float((g.position[:2] - centre) @ u) >= 0.0
            }
        self._reach: dict[tuple[int, tuple[float, float], int | None], bool] = {}
        self._graspable: dict[tuple[int, int | None], bool] = {}
        #: Per robot, the first stage from which it must let go: in the cell (a keep-out or
        #: sides given) a stage whose grasp points the draping arm or the robot's side rule
        #: out leaves it only :data:`RELEASE`, from then on. Without them such a stage is an
        #: error, as is one in which the robot never held the ply.
        self.forced_release: dict[int, int] = {}
        for robot in (GRASP1, GRASP2):
            for s in range(1, self.n_stages + 1):
                if self.nodes_of(robot, s) in ([], [RELEASE]):
                    in_cell = keepout is not None or self.sides is not None
                    on_edges = any(g.robot == robot and g.available(s) for g in self.grasp_points)
                    if in_cell and on_edges and s > 1 and self.settings.allow_release:
                        self.forced_release[robot] = s
                        break
                    avail = [
                        g
                        for g in self.grasp_points
                        if g.robot == robot and g.available(s) and g.index in self._on_side[robot]
                    ]
                    side = (
                        f" on its side of the ply (facing "
                        f"{math.degrees(self.sides[robot]):.0f} deg)"
                        if self.sides is not None and robot in self.sides
                        else ""
                    )
                    clear_of_mold = keepout is not None and any(
                        self._any_reachable(g.index, None) for g in avail
                    )
                    why = (
                        f"wherever the open jaw of the gripper clears the mold at its "
                        f"{len(avail)} grasp points left, it comes closer than "
                        f"{keepout.clearance_m * 1e3:.0f} mm to the draping arm rolling that "
                        "stage; place the draping robot elsewhere or use other stages"
                        if clear_of_mold
                        else f"the open jaw of the gripper cannot approach any of its {len(avail)} "
                        "grasp points left without touching the mold, at any location of the "
                        "search box; allow other edges (expert.grasp_edges) or use other stages"
                        if avail
                        else f"every grasp point on its edges{side} is conformed by then; use "
                        "fewer stages, allow more edges (expert.grasp_edges) or move the partition"
                    )
                    raise InfeasibleError(f"stage {s} leaves no grasp point for "
                                          f"{ROBOT_NAMES[robot]}: {why}")  # fmt: skip

    # --- grasp points and locations ------------------------------------------------------
    def nodes_of(self, robot: int, stage: int) -> list[int]:
        """The graph's nodes of ``robot`` in ``stage``.

        The grasp points it may hold then, and :data:`RELEASE` last when letting go is allowed
        and the stage is not the first (alone from the stage on which it must let go,
        :attr:`forced_release`).
        """
        forced = self.forced_release.get(robot)
        if forced is not None and stage >= forced:
            return [RELEASE]
        nodes = [
            g.index
            for g in self.grasp_points
            if g.robot == robot
            and g.available(stage)
            and g.index in self._on_side[robot]
            and self._any_reachable(g.index, stage)
        ]
        if self.settings.allow_release and stage > 1:
            nodes.append(RELEASE)  # let go of a ply it held: not before the first stage
        return nodes

    def _frame(self, g) -> np.ndarray:
        """Columns X (along the edge), Y (horizontal, out of the ply), Z (up) at a grasp point."""
        a, b = g.nodes
        ex = self.nodes[b] - self.nodes[a]
        ex /= np.linalg.norm(ex)
        ra, ca = a
        # the neighbour one link inside the ply from node a
        inner = {
            "y_min": (ra + 1, ca),
            "y_max": (ra - 1, ca),
            "x_min": (ra, ca + 1),
            "x_max": (ra, ca - 1),
        }[g.edge]
        out = self.nodes[a] - self.nodes[inner]
        ey = np.array([out[0], out[1], 0.0])
        exh = np.array([ex[0], ex[1], 0.0])
        if np.linalg.norm(exh) > 1e-9:
            exh /= np.linalg.norm(exh)
            ey -= (ey @ exh) * exh
        if np.linalg.norm(ey) < 1e-9:  # an edge hanging straight down a vertical face
            ey = np.cross([0.0, 0.0, 1.0], exh if np.linalg.norm(exh) > 1e-9 else [1.0, 0, 0])
        ey /= np.linalg.norm(ey)
        return np.column_stack([ex, ey, [0.0, 0.0, 1.0]])

    def location(self, gp: int | None, yz: tuple[float, float] | None) -> np.ndarray:
        """Grasp location (mold frame, m) of grasp point ``gp`` at lattice offsets ``(y, z)``.

        NaN for :data:`RELEASE`.
        """
        if gp == RELEASE:
            return np.full(3, np.nan)
        f = self._frames[gp]
        return self.grasp_points[gp].position + yz[0] * f[:, 1] + yz[1] * f[:, 2]

    def grasp_targets(self, gp: int, yz: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Return the positions of the grasp point's two nodes when held at ``yz``.

        They are one link apart along the edge, centred on the location.
        """
        c = self.location(gp, yz)
        half = 0.5 * self.link_m * self._frames[gp][:, 0]
        return c - half, c + half

    def heuristic_start(self, robot: int, stage: int, gp: int, z: float) -> tuple[float, float]:
        """Return a start location at height ``z`` (or lower) for the location search.

        The flap must reach the gripper from every held particle without stretching: a
        location ``l`` is within ``slack`` of the ply's length from each fixed particle ``j``,
        ``|l - x_j| <= slack * d_j * link`` with ``d_j`` the distance along the mesh from the
        grasp point. At height ``z`` each such bound allows an interval of Y; the start is the
        outermost Y inside all of them (the flap nearly taut: slack flaps lie down on the mold).
        Where no Y satisfies them all at ``z``, the height is lowered a lattice step at a time
        until one does (a short flap cannot be lifted high); a location the open jaw cannot
        reach is replaced by the nearest one it can.

        Bounding only by the nearest held particle, as before, put mold B's starts where the
        flap stretched 45-170 % (pulled against the far side of a ring of conformed particles)
        while locations 5 cm back held it at 0.4 %; under the strain bound such starts rank
        their grasp points last.
        """
        return self.nearest_reachable(gp, self.slack_start(robot, stage, gp, z), stage)

    def slack_start(self, robot: int, stage: int, gp: int, z: float) -> tuple[float, float]:
        """:meth:`heuristic_start` before the jaw's test and the lattice: ``(y, z)``, m."""
        fixed = self.fixed_mask(robot, stage)
        g = self.grasp_points[gp]
        rr, cc = np.nonzero(fixed)
        (ra, ca), (rb, cb) = g.nodes
        reach = self.settings.slack * self.link_m * np.hypot(rr - 0.5 * (ra + rb),
                                                             cc - 0.5 * (ca + cb))  # fmt: skip
        f = self._frames[gp]
        base = g.position - self.nodes[rr, cc]  # (m, 3)
        by = base @ f[:, 1]
        bz = base @ f[:, 2]
        b2 = np.einsum("ij,ij->i", base, base)
        step = self.settings.step_m
        y = 0.0
        # q_j = base_j + zk ez: |q_j + y ey|^2 <= reach_j^2 is a quadratic in y whose
        # linear term, q_j . ey = by_j, does not depend on zk (ey horizontal, ez vertical).
        disc0 = by * by - b2 + reach * reach
        for zk in np.arange(float(z), -0.5 * step, -step):
            disc = disc0 - 2.0 * zk * bz - zk * zk
            if (disc < 0).any():
                continue
            root = np.sqrt(disc)
            lo, hi = float((-by - root).max()), float((-by + root).min())
            if lo <= hi:
                y, z = hi, float(zk)
                break
        else:
            # Even at the mold no location keeps every bound: the closest approach to the
            # nearest held particle, as tight as the flap allows.
            k = int(np.argmin(reach))
            y, z = float(-by[k]), 0.0
        return y, z

    def snap(self, yz: tuple[float, float]) -> tuple[float, float]:
        """The nearest lattice location inside the bounds."""
        s = self.settings
        # Python's min and max, not np.clip: a million calls on mold E's keep-out plan, where
        # np.clip's dispatch on scalars cost 17 s.
        y = round(min(max(float(yz[0]), -s.y_range_m), s.y_range_m) / s.step_m) * s.step_m
        z = round(min(max(float(yz[1]), 0.0), s.max_height_m) / s.step_m) * s.step_m
        return (round(y, 9), round(z, 9))

    def in_bounds(self, yz: tuple[float, float]) -> bool:
        """Whether a location lies inside the search box."""
        s = self.settings
        return abs(yz[0]) <= s.y_range_m + 1e-12 and -1e-12 <= yz[1] <= s.max_height_m + 1e-12

    def _lattice(self) -> list[tuple[float, float]]:
        s = self.settings
        ny = int(round(s.y_range_m / s.step_m))
        nz = int(round(s.max_height_m / s.step_m))
        return [self.snap((i * s.step_m, k * s.step_m)) for i in range(-ny, ny + 1)
                for k in range(nz + 1)]  # fmt: skip

    def reachable_many(
        self, gp: int, yzs: list[tuple[float, float]], stage: int | None = None
    ) -> np.ndarray:
        """:meth:`reachable` for many lattice locations of one grasp point, in one memoised pass."""
        if self.keepout is None:
            stage = None  # the mold alone decides: the same in every stage
        todo = [yz for yz in yzs if (gp, yz, stage) not in self._reach]
        if todo and self.jaw is not None:
            f = self._frames[gp]
            pos = np.array([self.location(gp, yz) for yz in todo])
            n = len(todo)
            ok = self.jaw.reachable(
                pos,
                np.tile(f[:, 0], (n, 1)),
                np.tile(f[:, 1], (n, 1)),
                keepout=self.keepout if stage is not None else None,
                stage=stage,
            )
            self._reach.update(((gp, yz, stage), bool(o)) for yz, o in zip(todo, ok, strict=True))
        elif todo:
            self._reach.update(((gp, yz, stage), True) for yz in todo)
        return np.array([self._reach[(gp, yz, stage)] for yz in yzs], dtype=bool)

    def reachable(self, gp: int, yz: tuple[float, float], stage: int | None = None) -> bool:
        """Whether the open jaw can approach grasp point ``gp`` held at ``yz`` in ``stage``.

        Some orientation of the approach cone keeps gripper and wrist clear of the mold
        (:class:`plans.grasp.approach.JawApproach`) and, with a keep-out, of the arms placed
        before as they are in ``stage``; where none does, no robot position can hold the ply
        there, so the search never goes there. Always True without the check. ``stage`` None
        asks about the mold alone.
        """
        return bool(self.reachable_many(gp, [yz], stage)[0])

    def allowed(self, gp: int, yz: tuple[float, float], stage: int | None = None) -> bool:
        """Whether the search may hold ``gp`` at ``yz``: in the box and reachable by the jaw."""
        return self.in_bounds(yz) and self.reachable(gp, yz, stage)

    def _any_reachable(self, gp: int, stage: int | None = None) -> bool:
        if self.jaw is None:
            return True
        if self.keepout is None:
            stage = None
        key = (gp, stage)
        if key not in self._graspable:
            s = self.settings
            top = [self.snap((y, s.max_height_m)) for y in (0.0, s.y_range_m, -s.y_range_m)]
            lattice = self._lattice()
            # The rest of the lattice a chunk at a time, up to the first reachable location.
            chunks = (lattice[i : i + 128] for i in range(0, len(lattice), 128))
            self._graspable[key] = bool(self.reachable_many(gp, top, stage).any()) or any(
                self.reachable_many(gp, c, stage).any() for c in chunks
            )
        return self._graspable[key]

    def nearest_reachable(
        self, gp: int, yz: tuple[float, float], stage: int | None = None
    ) -> tuple[float, float]:
        """The lattice location the jaw can reach nearest to ``yz`` (higher first on ties)."""
        yz = self.snap(yz)
        if self.reachable(gp, yz, stage):
            return yz
        s = self.settings
        step = s.step_m
        span = int(round(max(2 * s.y_range_m, s.max_height_m) / step)) + 1
        for k in range(1, span + 1):
            ring = {
                self.snap((yz[0] + i * step, yz[1] + j * step))
                for i in range(-k, k + 1)
                for j in range(-k, k + 1)
                if max(abs(i), abs(j)) == k
            }
            ring = sorted(
                (c for c in ring if self.in_bounds(c) and c != yz),
                key=lambda c: ((c[0] - yz[0]) ** 2 + (c[1] - yz[1]) ** 2, -c[1], c[0]),
            )
            if ring:
                ok = self.reachable_many(gp, ring, stage)
                if ok.any():
                    return ring[int(np.argmax(ok))]
        raise InfeasibleError(
            f"grasp point {gp}: the open jaw reaches no location of the search box"
        )  # not reached for the grasp points of nodes_of, which each reach one

    # --- masks ------------------------------------------------------------------------------
    def fixed_mask(self, robot: int | None, stage: int) -> np.ndarray:
        """Particles held at their draped positions during ``stage`` (grasp nodes not included).

        Conformed particles (stages before ``stage``) always; for one robot's plan also the
        other robot's partition (Sec. 6.4); ``robot=None`` is the combined plan.
        """
        fixed = self.stage < stage
        if robot is not None:
            fixed = fixed | (self.partition == (GRASP2 if robot == GRASP1 else GRASP1))
        return fixed

    def tested_mask(self, robot: int | None, stage: int) -> np.ndarray:
        """Return the free particles whose contact with the mold counts.

        Those due in a later stage than ``stage``, on the robot's side (or anywhere, for the
        combined plan).
        """
        tested = self.stage > stage
        if robot is not None:
            tested &= (self.partition == robot) | (self.partition == ON_LINE)
        return tested

    # --- evaluation -----------------------------------------------------------------------
    def solve(
        self,
        robot: int | None,
        stage: int,
        holds: list[tuple[int, tuple[float, float]]],
        warm: SolveResult | np.ndarray | None = None,
    ) -> SolveResult:
        """Solve the ply state of ``stage`` with grasp points held at lattice locations.

        :data:`RELEASE` entries hold nothing.
        """
        fixed = self.fixed_mask(robot, stage).copy()
        targets = self.nodes.copy()
        for gp, yz in holds:
            if gp == RELEASE:
                continue
            a, b = self.grasp_points[gp].nodes
            pa, pb = self.grasp_targets(gp, yz)
            fixed[a] = fixed[b] = True
            targets[a], targets[b] = pa, pb
        return self.solver.solve(fixed, targets, warm=warm)

    def _signed_energy(self, state: SolveResult) -> float:
        """``U`` before its absolute value, J.

        The deformation energy plus the free particles' lift above their draped heights (m g h).
        """
        b = state.breakdown
        free = ~state.fixed
        dz = (state.positions[..., 2] - self.nodes[..., 2]) * free
        return b.spring_j + b.shear_j + b.bending_j + float(dz.sum()) * self.particle_weight_n

    def max_strain(self, x: np.ndarray) -> float:
        """Largest link strain of ply state ``x`` ``(rows, cols, 3)``: length / link - 1."""
        d = max(
            float(np.einsum("ijk,ijk->ij", a, a).max()) if a.size else 0.0
            for a in (x[:, 1:] - x[:, :-1], x[1:] - x[:-1])
        )
        return math.sqrt(d) / self.link_m - 1.0

    def price(self, robot: int | None, stage: int, state: SolveResult) -> StageEval:
        """The stage term of Eq. 3 for a solved state, plus the strain bound's penalty."""
        s = self.settings
        x = state.positions
        free = ~state.fixed
        energy = abs(self._signed_energy(state))
        tested = self.tested_mask(robot, stage) & free
        if tested.any():
            d = self.field.distance(x[tested])
            colliding = np.zeros_like(tested)
            colliding[tested] = d < s.collision_threshold_m
        else:
            colliding = np.zeros_like(tested)
        n_c, n_f = int(colliding.sum()), int(tested.sum())
        cost = s.w_energy * energy / self.energy_ref_j / self.n_stages
        cost += s.w_collision * (n_c / n_f if n_f else 0.0)
        strain = self.max_strain(x)
        if strain > s.max_link_strain:
            cost += STRAIN_PENALTY * (strain / s.max_link_strain - 1.0)
        if not state.converged:
            cost = math.inf  # an unconverged state is not a state of the ply; never choose it
        return StageEval(cost, energy, n_c, n_f, state.converged, colliding, strain)

    def energy_gradient(self, state: SolveResult, holds: list[tuple[int, tuple]]) -> np.ndarray:
        """Gradient of the stage's energy cost term over each hold's (Y, Z), shape ``(k, 2)``.

        At an equilibrium the free particles' own derivatives vanish (the envelope theorem), so
        the derivative of the energy ``U`` of :meth:`price` with respect to where a gripper holds
        is the derivative of the deformation energy with respect to the held particles alone,
        the reaction the gripper feels, projected on the lattice axes. It costs one gradient
        evaluation instead of two or four extra solves per lattice step.
        """
        s = self.settings
        x = state.positions
        sign = 1.0 if self._signed_energy(state) >= 0.0 else -1.0
        g = self.solver.gradient(x)
        g[..., 2] -= self.particle_weight_n  # a held particle's own weight is not in U
        out = np.zeros((len(holds), 2))
        for k, (gp, _) in enumerate(holds):
            a, bn = self.grasp_points[gp].nodes
            f = self._frames[gp]
            out[k] = (g[a] + g[bn]) @ f[:, 1:]
        return sign * s.w_energy / self.energy_ref_j / self.n_stages * out

    def transition_cost(self, loc_a: np.ndarray, loc_b: np.ndarray) -> float:
        """``w3 * ||l_a - l_b|| / d_ref``: the regrasp term of Eq. 3 between two stages.

        Letting go (a NaN location, :data:`RELEASE`) costs nothing; a released ply is not
        picked up again (infinite).
        """
        if math.isnan(loc_b[0]):
            return 0.0
        if math.isnan(loc_a[0]):
            return math.inf
        s = self.settings
        return s.w_regrasp * float(np.linalg.norm(loc_a - loc_b)) / s.regrasp_ref_m

    def transition_costs(self, loc_a: np.ndarray, loc_b: np.ndarray) -> np.ndarray:
        """:meth:`transition_cost` between broadcast arrays of locations ``(..., 3)``."""
        s = self.settings
        a, b = np.asarray(loc_a, dtype=float), np.asarray(loc_b, dtype=float)
        dist = np.linalg.norm(a - b, axis=-1)
        let_go, released = np.isnan(b).any(axis=-1), np.isnan(a).any(axis=-1)
        cost = s.w_regrasp * np.where(let_go | released, 0.0, dist) / s.regrasp_ref_m
        return np.where(released & ~let_go, np.inf, cost)
