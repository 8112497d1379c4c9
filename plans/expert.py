"""The expert input of Sec. 5 (stages, virtual partition, grasp points), from the job or made.

The paper has a technician draw these; here whatever the job leaves out is generated from the
draped net: stages as bands of geodesic distance from the seed, a partition through the seed
along the ply's long axis, grasp points on each partition's free edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from plans.drape.kinematic import KinematicDrape
from plans.errors import InfeasibleError, JobError
from plans.job import EDGES, ROBOTS, ExpertSpec

# Partition labels of nodes.
GRASP1, GRASP2, ON_LINE = 0, 1, -1

# Neighbour offsets for geodesic distances on the net: the 8 king moves and the 8 knight
# moves. Knight moves cut Dijkstra's metric error on a grid from ~8 % to ~3 %.
_OFFSETS = ((0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1))


@dataclass(frozen=True)
class GraspPoint:
    """A place a gripper can hold the ply: the midpoint of two consecutive edge nodes (Sec. 6.1).

    Attributes:
        index: Position in the plan's list of grasp points.
        nodes: The two nodes ``((r0, c0), (r1, c1))``.
        position: Draped midpoint in the mold frame (3,), m.
        edge: Which ply edge: ``x_min``, ``x_max``, ``y_min`` or ``y_max``.
        robot: 0 for grasp1, 1 for grasp2.
        last_stage: Last stage during which it can be held: the stage that conforms the first
            of its two nodes (the gripper lets go as the roller reaches it).
    """

    index: int
    nodes: tuple[tuple[int, int], tuple[int, int]]
    position: np.ndarray
    edge: str
    robot: int
    last_stage: int

    def available(self, stage: int) -> bool:
        """Whether the grasp point can be held while stage ``stage`` (1-based) is draped."""
        return 1 <= stage <= self.last_stage


@dataclass(frozen=True)
class ExpertInput:
    """Stages, partition and grasp points of a draped ply.

    Attributes:
        n_stages: Number of stages excluding stage 0.
        stage: Stage at which each node is conformed, ``(rows, cols)`` ints in 1..n_stages.
        partition: Robot side of each node, ``(rows, cols)``: 0 grasp1, 1 grasp2, -1 on the line.
        geodesic: Geodesic distance of each node along the draped ply from the seed (or from
            the partition line, for bands grown from it), m.
        grasp_points: Every grasp point, on the edges each robot may grasp.
        automatic: Which parts were generated (``stages``, ``partition``, ``grasp_edges``).
    """

    n_stages: int
    stage: np.ndarray
    partition: np.ndarray
    geodesic: np.ndarray
    grasp_points: tuple[GraspPoint, ...]
    automatic: tuple[str, ...]

    def grasp_points_of(self, robot: int) -> tuple[GraspPoint, ...]:
        """The grasp points of one robot (0 or 1)."""
        return tuple(g for g in self.grasp_points if g.robot == robot)


def geodesic_distance(nodes: np.ndarray, source: tuple[int, int] | np.ndarray) -> np.ndarray:
    """Shortest distances (m) along the draped net ``(rows, cols, 3)``.

    Args:
        nodes: The draped net.
        source: The node ``(row, col)`` to measure from, or a mask ``(rows, cols)`` of nodes
            (the distance to the nearest of them).
    """
    rows, cols = nodes.shape[:2]
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst, w = [], [], []
    for dr, dc in _OFFSETS:
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        a = idx[r0:r1, c0:c1]
        b = idx[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
        d = np.linalg.norm(
            nodes[r0 + dr : r1 + dr, c0 + dc : c1 + dc] - nodes[r0:r1, c0:c1], axis=-1
        )
        src.append(a.ravel())
        dst.append(b.ravel())
        w.append(d.ravel())
    g = coo_matrix(
        (np.concatenate(w), (np.concatenate(src), np.concatenate(dst))),
        shape=(rows * cols, rows * cols),
    ).tocsr()
    if isinstance(source, np.ndarray) and source.dtype == bool:
        starts = idx[source].tolist()
        dist = dijkstra(g, directed=False, indices=starts, min_only=True)
    else:
        dist = dijkstra(g, directed=False, indices=int(idx[tuple(source)]))
    return dist.reshape(rows, cols)


def band_stages(geodesic: np.ndarray, n_stages: int, equal_share: bool = False) -> np.ndarray:
    """Stage of each node: bands of increasing geodesic distance, the seed in stage 1.

    Args:
        geodesic: Distance of every node from the seed (or the partition line), m.
        n_stages: Number of bands.
        equal_share: Put the band edges at quantiles of the distances, so every stage
            conforms about the same share of the ply, instead of at equal widths. Equal widths
            can leave the last band only the ply's corners, with no grasp point left to hold.
            Nodes at one distance always share a stage (a symmetric ply stays symmetric).
    """
    top = float(geodesic.max())
    if top <= 0.0:
        raise InfeasibleError("the ply has a single node; it cannot be staged")
    if equal_share:
        edges = np.quantile(geodesic.ravel(), np.arange(1, n_stages) / n_stages)
        stage = 1 + np.searchsorted(edges + 1e-9, geodesic, side="left")
    else:
        stage = np.ceil(geodesic / top * n_stages - 1e-9).astype(int)
    stage = np.clip(stage, 1, n_stages)
    counts = np.bincount(stage.ravel(), minlength=n_stages + 1)[1:]
    if (counts == 0).any():
        empty = int(np.flatnonzero(counts == 0)[0]) + 1
        raise InfeasibleError(
            f"{n_stages} stages are too many for this ply: stage {empty} would hold no node; "
            "use fewer stages or a shorter link_mm"
        )
    return stage


def polygon_stages(nodes: np.ndarray, polygons) -> np.ndarray:
    """Stage of each node from the expert's top-view polygons (the first one holding it)."""
    from matplotlib.path import Path as MplPath

    rows, cols = nodes.shape[:2]
    xy = nodes[..., :2].reshape(-1, 2)
    stage = np.zeros(rows * cols, dtype=int)
    for k, poly in enumerate(polygons, start=1):
        inside = MplPath(np.asarray(poly)).contains_points(xy, radius=1e-9)
        stage[(stage == 0) & inside] = k
    if (stage == 0).any():
        j = int(np.flatnonzero(stage == 0)[0])
        raise JobError(
            f"'expert.stages' polygons leave {int((stage == 0).sum())} ply nodes uncovered "
            f"(e.g. node row {j // cols}, col {j % cols} at x={xy[j, 0] * 1e3:.0f} mm, "
            f"y={xy[j, 1] * 1e3:.0f} mm); extend the polygons to cover the whole draped ply"
        )
    used = np.unique(stage)
    if len(used) != len(polygons):
        missing = sorted(set(range(1, len(polygons) + 1)) - set(used.tolist()))
        raise JobError(
            f"'expert.stages' polygon {missing[0]} holds no ply node (earlier polygons cover "
            "it or it lies off the ply); remove it or redraw the stages"
        )
    return stage.reshape(rows, cols)


def axis_partition(shape: tuple[int, int], seed_node: tuple[int, int]) -> np.ndarray:
    """Split the ply by a line through the seed along its long axis.

    A ply longer along y (more rows) is split into its -x half (grasp1) and +x half (grasp2);
    a ply longer along x into its -y half (grasp1) and +y half (grasp2).
    """
    rows, cols = shape
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    side = (cc - seed_node[1]) if rows >= cols else (rr - seed_node[0])
    return np.where(side < 0, GRASP1, np.where(side > 0, GRASP2, ON_LINE)).astype(np.int8)


def _turned(fiber_angle_rad: float) -> bool:
    """Whether the net's columns run closer to the mold's y axis than to its x axis."""
    return abs(math.sin(fiber_angle_rad)) > abs(math.cos(fiber_angle_rad)) + 1e-9


def _turned_partition(drape) -> tuple[np.ndarray, dict[str, tuple[str, ...]]]:
    """:func:`axis_partition` for a net turned by more than 45 degrees, in the mold's axes.

    The rule is the unturned net's, read in the mold frame: a ply at least as long along the
    mold's y as along its x is split into its -x half (grasp1) and +x half (grasp2), else into
    its -y and +y halves; the net's rows then run along the mold's x, so the split is by row.
    Each robot holds the far edge of its half. Without this a square ply at 90 degrees put
    the grasping robots' halves before and behind the mold, where the draping robot stands.
    """
    rows, cols = drape.shape
    rs, cs = drape.seed_node
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    # Turned, the columns (warp) run along the mold's y and the rows along its x.
    by_row = cols >= rows
    side = (rr - rs) if by_row else (cc - cs)
    axis = 0 if by_row else 1  # the mold axis across the split
    lo = np.where(side < 0, GRASP1, np.where(side > 0, GRASP2, ON_LINE)).astype(np.int8)
    mean = [float(drape.nodes[..., axis][lo == g].mean()) for g in (GRASP1, GRASP2)]
    names = ("y_min", "y_max") if by_row else ("x_min", "x_max")
    if mean[0] > mean[1]:  # the low indices lie on the mold's + side: swap the robots
        lo = np.where(lo == GRASP1, GRASP2, np.where(lo == GRASP2, GRASP1, lo)).astype(np.int8)
        names = names[::-1]
    return lo, {"grasp1": (names[0],), "grasp2": (names[1],)}


def line_side(nodes: np.ndarray, line) -> np.ndarray:
    """Signed top-view distance (m) of nodes from a directed line, positive on its left."""
    (ax, ay), (bx, by) = line
    d = np.array([bx - ax, by - ay])
    d /= np.linalg.norm(d)
    rel = nodes[..., :2] - np.array([ax, ay])
    return d[0] * rel[..., 1] - d[1] * rel[..., 0]


def line_partition(nodes: np.ndarray, line, link_m: float) -> np.ndarray:
    """Split the ply by the expert's directed line in the top view: grasp1 on its left."""
    side = line_side(nodes, line)
    tol = 0.25 * link_m
    part = np.where(side > tol, GRASP1, np.where(side < -tol, GRASP2, ON_LINE)).astype(np.int8)
    for label, name in ((GRASP1, "grasp1 (left)"), (GRASP2, "grasp2 (right)")):
        if not (part == label).any():
            raise JobError(
                f"'expert.partition.line_mm' leaves no ply node on the {name} side; the line "
                "must cross the draped ply"
            )
    return part


def edge_pairs(rows: int, cols: int) -> list[tuple[str, tuple[int, int], tuple[int, int]]]:
    """Consecutive node pairs along each ply edge, in a fixed order."""
    out = []
    for c in range(cols - 1):
        out.append(("y_min", (0, c), (0, c + 1)))
    for c in range(cols - 1):
        out.append(("y_max", (rows - 1, c), (rows - 1, c + 1)))
    for r in range(rows - 1):
        out.append(("x_min", (r, 0), (r + 1, 0)))
    for r in range(rows - 1):
        out.append(("x_max", (r, cols - 1), (r + 1, cols - 1)))
    return out


def grasp_points(
    drape: KinematicDrape,
    stage: np.ndarray,
    partition: np.ndarray,
    edges: dict[str, tuple[str, ...]] | None,
) -> tuple[GraspPoint, ...]:
    """Grasp points on the free edges of each partition (Sec. 6.1).

    A pair belongs to a robot when neither node is on the other robot's side; pairs on the
    partition line itself are shared by nobody. ``edges`` restricts each robot to some edges.
    """
    rows, cols = drape.shape
    allowed = (
        {r: set(EDGES) for r in ROBOTS}
        if edges is None
        else {r: set(edges.get(r, EDGES)) for r in ROBOTS}
    )
    out: list[GraspPoint] = []
    for edge, a, b in edge_pairs(rows, cols):
        labels = {int(partition[a]), int(partition[b])}
        sides = labels - {ON_LINE}
        if len(sides) != 1:
            continue
        robot = sides.pop()
        if edge not in allowed[ROBOTS[robot]]:
            continue
        out.append(
            GraspPoint(
                index=len(out),
                nodes=(a, b),
                position=0.5 * (drape.nodes[a] + drape.nodes[b]),
                edge=edge,
                robot=robot,
                last_stage=int(min(stage[a], stage[b])),
            )
        )
    for robot in (GRASP1, GRASP2):
        if not any(g.robot == robot for g in out):
            raise JobError(
                f"no grasp point is left for {ROBOTS[robot]}: its partition has none of the "
                "allowed edges; check 'expert.grasp_edges' and 'expert.partition'"
            )
    return tuple(out)


def expert_input(
    drape: KinematicDrape, spec: ExpertSpec, default_stages: int | None = None
) -> ExpertInput:
    """Combine the job's expert input with generated parts for what it leaves out.

    Args:
        drape: The fully draped ply.
        spec: The job's expert input.
        default_stages: Stage count when the job gives none (the paper's count for a
            built-in mold); by default one band per three links of geodesic radius.
    """
    auto = []
    edges = spec.grasp_edges
    if spec.partition_line is not None:
        part = line_partition(drape.nodes, spec.partition_line, drape.link_m)
    elif _turned(drape.fiber_angle_rad):
        part, auto_edges = _turned_partition(drape)
        auto.append("partition")
        edges = auto_edges if edges is None else edges
    else:
        part = axis_partition(drape.shape, drape.seed_node)
        auto.append("partition")
        if edges is None:
            # Each grasping robot stands on its side of the mold and holds the far edge of its
            # half, the edge parallel to the partition (the paper's experts pick these too).
            rows, cols = drape.shape
            edges = (
                {"grasp1": ("x_min",), "grasp2": ("x_max",)}
                if rows >= cols
                else {"grasp1": ("y_min",), "grasp2": ("y_max",)}
            )
    if spec.band_origin == "partition":
        line = part == ON_LINE
        if not line.any():  # the expert's line runs between nodes: take the nearest ones
            dist = np.abs(line_side(drape.nodes, spec.partition_line))
            line = dist <= dist.min() + 0.5 * drape.link_m
        geo = geodesic_distance(drape.nodes, line)
    else:
        geo = geodesic_distance(drape.nodes, drape.seed_node)
    if spec.stage_polygons is not None:
        stage = polygon_stages(drape.nodes, spec.stage_polygons)
        n = len(spec.stage_polygons)
    else:
        n = spec.n_stages if spec.n_stages is not None else default_stages
        if n is None:
            n = default_stage_count(float(geo.max()), drape.link_m)
        stage = band_stages(geo, n)
        auto.insert(0, "stages")
    if spec.grasp_edges is None:
        auto.append("grasp_edges")

    def short_of_grasps(gps) -> list[str]:
        return [
            ROBOTS[r]
            for r in (GRASP1, GRASP2)
            if not any(g.robot == r and g.available(n) for g in gps)
        ]

    gps = grasp_points(drape, stage, part, edges)
    if spec.grasp_edges is None and edges is not None and short_of_grasps(gps):
        # The far edge alone can be conformed before the last stage (a ply wider than long
        # along the partition): then the robot may use every edge of its half.
        short = short_of_grasps(gps)
        edges = {r: (EDGES if r in short else edges[r]) for r in ROBOTS}
        gps = grasp_points(drape, stage, part, edges)
    if spec.stage_polygons is None and short_of_grasps(gps):
        # Equal-width bands left the last stage only corners: give each band an equal share.
        stage = band_stages(geo, n, equal_share=True)
        gps = grasp_points(drape, stage, part, edges)
    return ExpertInput(n, stage, part, geo, gps, tuple(auto))


def default_stage_count(geodesic_max_m: float, link_m: float) -> int:
    """Stages for a user mold: one band per three links of geodesic radius, 2 to 20."""
    return int(np.clip(round(geodesic_max_m / (3.0 * link_m)), 2, 20))
