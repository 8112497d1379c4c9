"""Job files: which mold, which ply, which material and process, and the expert's input.

YAML in, frozen dataclasses in SI units out; millimetres and degrees exist only in the file.
Every problem names the key (and the line) so the user can fix it; nothing is guessed.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from plans import builtin_molds
from plans.errors import JobError, LayupError
from plans.material import Material, Process

EDGES = ("x_min", "x_max", "y_min", "y_max")
_YAML11_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")
ROBOTS = ("grasp1", "grasp2")


@dataclass(frozen=True)
class MoldSpec:
    """Where the mold comes from: a built-in name, or a mesh file with its units."""

    builtin: str | None = None
    file: Path | None = None
    units: str = "mm"
    flange_m: float = 0.0
    offset_m: float = 0.0

    def load(self):
        """Return the :class:`plans.mold.Mold`, offset by ``offset_m`` (the plies below)."""
        from plans import mold  # mold imports trimesh lazily; keep job parsing light

        if self.builtin is not None:
            m = mold.builtin(self.builtin)
        else:
            assert self.file is not None
            m = mold.load_mesh_mold(self.file, self.units, self.flange_m)
        if self.offset_m > 0.0:
            from plans.stack import offset_mold

            m = offset_mold(m, self.offset_m)
        return m


@dataclass(frozen=True)
class PlySpec:
    """The flat ply and its mesh.

    Attributes:
        width_m: Extent along the mold's x axis before the fibre rotation (the warp), m.
        length_m: Extent along y (the weft), m.
        link_m: Mesh link length, m.
        fiber_angle_rad: Rotation of the warp from the mold's x axis, rad.
    """

    width_m: float
    length_m: float
    link_m: float
    fiber_angle_rad: float = 0.0

    @property
    def cols(self) -> int:
        """Nodes across the width."""
        return int(round(self.width_m / self.link_m)) + 1

    @property
    def rows(self) -> int:
        """Nodes along the length."""
        return int(round(self.length_m / self.link_m)) + 1


@dataclass(frozen=True)
class StrokeSpec:
    """A drape path's end points on the mold (mold frame, m); z is taken from the mold."""

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]


@dataclass(frozen=True)
class ExpertSpec:
    """The expert input of Sec. 5; anything left as ``None`` is generated automatically.

    Attributes:
        n_stages: Number of drape stages (bands of geodesic distance).
        band_origin: What the bands grow from: ``seed`` (rings round the seed) or
            ``partition`` (strips either side of the partition line, so each grasping robot
            holds one flap that shrinks towards its far edge).
        stage_polygons: Explicit stage regions in the mold's top view, in drape order; each
            ``(k, 2)`` array of (x, y) m. A node belongs to the first polygon holding it.
        partition_line: Two points (x, y) m; grasp1 holds the ply left of the directed line.
        grasp_edges: For each grasping robot, the ply edges it may grasp.
        drape_paths: For each stage, the strokes of the roller.
    """

    n_stages: int | None = None
    band_origin: str = "seed"
    stage_polygons: tuple[tuple[tuple[float, float], ...], ...] | None = None
    partition_line: tuple[tuple[float, float], tuple[float, float]] | None = None
    grasp_edges: dict[str, tuple[str, ...]] | None = None
    drape_paths: tuple[tuple[StrokeSpec, ...], ...] | None = None


@dataclass(frozen=True)
class LaminatePly:
    """One ply of a laminate.

    Attributes:
        ply: Its flat rectangle, mesh link and fibre angle (for a polygon outline, the
            fibre-aligned rectangle of whole links about the seed that covers it).
        thickness_m: Its cured thickness in the stack, m; the plies above lie on it.
        outline_xy: A polygon outline in the flat pattern, ``(x, y)`` m about the seed along
            the mold's axes, or None for the rectangle.
        expert: Its own expert input, or None for the job's.
        where: ``file: line N`` of its entry, for messages about it.
    """

    ply: PlySpec
    thickness_m: float
    outline_xy: tuple[tuple[float, float], ...] | None = None
    expert: ExpertSpec | None = None
    where: str = ""


@dataclass(frozen=True)
class Job:
    """Everything the planner needs to know about one ply, or a laminate, on one mold.

    A laminate job lists its ``plies`` (``ply`` is then the first one's); :meth:`ply_job`
    gives the job of one of them, on the mold offset by the plies below it.
    ``ply_index`` is set on such a job: which ply of its file it is.
    """

    name: str
    mold: MoldSpec
    ply: PlySpec
    seed_xy: tuple[float, float] | None = None
    material: Material = field(default_factory=Material)
    process: Process = field(default_factory=Process)
    expert: ExpertSpec = field(default_factory=ExpertSpec)
    source: str | None = None
    plies: tuple[LaminatePly, ...] = ()
    ply_index: int | None = None

    @property
    def is_laminate(self) -> bool:
        """Whether the job lists plies."""
        return bool(self.plies)

    def stack_offset_m(self, k: int) -> float:
        """Thickness of plies ``0 .. k - 1``, m: how far ply ``k``'s surface is off the mold."""
        return float(sum(p.thickness_m for p in self.plies[:k]))

    def ply_job(self, k: int) -> Job:
        """The single-ply job of ply ``k`` (from 0), on the mold offset by the plies below.

        It has the ply's rectangle (or its outline's net), fibre angle and expert input.
        """
        if not 0 <= k < len(self.plies):
            raise LayupError(f"job '{self.name}' has no ply {k + 1} (it has {len(self.plies)})")
        lp = self.plies[k]
        return dataclasses.replace(
            self,
            name=f"{self.name}-ply{k + 1:02d}",
            mold=dataclasses.replace(self.mold, offset_m=self.stack_offset_m(k)),
            ply=lp.ply,
            expert=lp.expert if lp.expert is not None else self.expert,
            plies=(),
            ply_index=k,
        )


# --- YAML with line numbers ---------------------------------------------------------------
class _Doc:
    """A parsed YAML document that remembers the line of every key."""

    def __init__(self, text: str, source: str):
        self.source = source
        self.lines: dict[str, int] = {}
        try:
            node = yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" line {mark.line + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise JobError(f"{source}:{where}: malformed YAML: {problem}") from None
        if node is None:
            raise JobError(f"{source}: the job file is empty; it needs at least 'mold' and 'ply'")
        self.data = self._convert(node, "")

    def _convert(self, node: yaml.Node, path: str) -> Any:
        self.lines.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            out: dict[str, Any] = {}
            for k, v in node.value:
                key = str(k.value)
                sub = f"{path}.{key}" if path else key
                if key in out:
                    raise JobError(f"{self.where(sub)}: key '{sub}' is given twice")
                self.lines[sub] = k.start_mark.line + 1
                out[key] = self._convert(v, sub)
            return out
        if isinstance(node, yaml.SequenceNode):
            return [self._convert(v, f"{path}[{i}]") for i, v in enumerate(node.value)]
        return yaml.SafeLoader(" ").construct_object(node, deep=True)

    def where(self, path: str) -> str:
        line = self.lines.get(path)
        while line is None and "." in path:
            path = path.rsplit(".", 1)[0]
            line = self.lines.get(path)
        return f"{self.source}: line {line}" if line else self.source


class _Reader:
    """Typed access to a mapping of the document, with errors that name key and line."""

    def __init__(self, doc: _Doc, data: Any, path: str):
        self.doc = doc
        self.path = path
        if not isinstance(data, dict):
            raise JobError(f"{doc.where(path)}: '{path}' must be a mapping of keys to values")
        self.data = data

    def key(self, k: str) -> str:
        return f"{self.path}.{k}" if self.path else k

    def fail(self, k: str, msg: str) -> JobError:
        return JobError(f"{self.doc.where(self.key(k))}: {msg}")

    def only(self, allowed: set[str]) -> None:
        for k in self.data:
            if k not in allowed:
                raise self.fail(
                    k, f"unknown key '{self.key(k)}'; expected one of {', '.join(sorted(allowed))}"
                )

    def number(self, k: str, lo: float, hi: float, default: float | None = None) -> float:
        if k not in self.data:
            if default is None:
                raise JobError(f"{self.doc.where(self.path)}: missing key '{self.key(k)}'")
            return default
        v = self.data[k]
        if isinstance(v, str) and _YAML11_FLOAT.fullmatch(v.strip()):
            # YAML 1.1 reads 1.124e10 (no '.', no sign in the exponent) as a string.
            v = float(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(k, f"'{self.key(k)}' must be a number, not {v!r}")
        v = float(v)
        if not (math.isfinite(v) and lo <= v <= hi):
            raise self.fail(k, f"'{self.key(k)}' = {v:g} is out of range; use {lo:g} to {hi:g}")
        return v

    def string(self, k: str, default: str | None = None) -> str:
        if k not in self.data:
            if default is None:
                raise JobError(f"{self.doc.where(self.path)}: missing key '{self.key(k)}'")
            return default
        v = self.data[k]
        if not isinstance(v, str):
            raise self.fail(k, f"'{self.key(k)}' must be a string, not {v!r}")
        return v

    def point(self, value: Any, k: str) -> tuple[float, float]:
        if (
            not isinstance(value, list)
            or len(value) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
            or not all(math.isfinite(float(x)) for x in value)
        ):
            raise self.fail(k, f"'{self.key(k)}' must be a point [x, y] in mm, not {value!r}")
        return (float(value[0]) * 1e-3, float(value[1]) * 1e-3)

    def sub(self, k: str) -> _Reader:
        return _Reader(self.doc, self.data.get(k, {}), self.key(k))


def _yaml_key(field_name: str) -> tuple[str, float]:
    """YAML spelling of a dataclass field and the factor from YAML to SI."""
    if field_name.endswith("_mps"):
        return field_name[:-4] + "_mm_s", 1e-3
    if field_name.endswith("_m") and not field_name.endswith("_n_m"):
        return field_name[:-2] + "_mm", 1e-3
    if field_name.endswith("_rad"):
        return field_name[:-4] + "_deg", math.pi / 180.0
    return field_name, 1.0


def _dataclass_section(reader: _Reader, cls: type) -> Any:
    """Build a dataclass from a section whose keys are its fields in YAML units."""
    fields = {}
    names = {}
    for f in dataclasses.fields(cls):
        key, factor = _yaml_key(f.name)
        names[key] = (f, factor)
    reader.only(set(names))
    for key, value in reader.data.items():
        f, factor = names[key]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, str):
            fields[f.name] = reader.string(key)
        elif isinstance(default, tuple):
            if not isinstance(value, list) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
            ):
                raise reader.fail(key, f"'{reader.key(key)}' must be a list of numbers")
            fields[f.name] = tuple(float(x) * factor for x in value)
        else:
            fields[f.name] = reader.number(key, -math.inf, math.inf) * factor
    try:
        return cls(**fields)
    except LayupError as exc:
        # The dataclass knows the valid range; add the line of the section.
        raise JobError(f"{reader.doc.where(reader.path)}: {exc}") from None


def parse_job(text: str, source: str = "<job>", base_dir: Path | None = None) -> Job:
    """Parse a job from YAML text.

    Args:
        text: The YAML document.
        source: Name used in error messages (the file's path).
        base_dir: Directory that a relative ``mold.file`` is resolved against.

    Raises:
        JobError: malformed YAML, an unknown key, a wrong type, an out-of-range value.
    """
    doc = _Doc(text, source)
    top = _Reader(doc, doc.data, "")
    top.only({"name", "mold", "ply", "plies", "drape", "material", "process", "expert"})
    if "mold" not in top.data:
        raise JobError(f"{source}: missing section 'mold'")
    if "ply" not in top.data and "plies" not in top.data:
        raise JobError(f"{source}: missing section 'ply' (or 'plies', for a laminate)")

    mold_r = top.sub("mold")
    mold_r.only({"builtin", "file", "units", "flange_mm"})
    if ("builtin" in mold_r.data) == ("file" in mold_r.data):
        raise JobError(
            f"{doc.where('mold')}: 'mold' needs exactly one of 'builtin' (a name such as D) "
            "or 'file' (an STL, OBJ or PLY path)"
        )
    if "builtin" in mold_r.data:
        name = str(mold_r.data["builtin"])
        known = list(builtin_molds.SPECS)
        if name not in known and name.upper() not in known and name.lower() not in known:
            raise mold_r.fail(
                "builtin", f"unknown built-in mold '{name}'; choose one of {', '.join(known)}"
            )
        mold = MoldSpec(builtin=name)
        if set(mold_r.data) - {"builtin"}:
            extra = sorted(set(mold_r.data) - {"builtin"})[0]
            raise mold_r.fail(extra, f"'mold.{extra}' only applies to a mold file")
    else:
        file = Path(mold_r.string("file")).expanduser()
        if not file.is_absolute() and base_dir is not None:
            file = base_dir / file
        units = mold_r.string("units", "mm")
        if units not in ("mm", "m"):
            raise mold_r.fail("units", f"'mold.units' = '{units}' is not a unit; use mm or m")
        flange = mold_r.number("flange_mm", 0.0, 500.0, 0.0) * 1e-3
        mold = MoldSpec(file=file, units=units, flange_m=flange)

    ply_r = top.sub("ply")
    laminate = "plies" in top.data
    if laminate:
        # With plies, 'ply' holds what every ply has unless it says otherwise.
        ply_r.only(set(_PLY_KEYS))
        ply = None
    else:
        ply_r.only(set(_PLY_KEYS))
        ply = _parse_ply(ply_r, {})

    drape_r = top.sub("drape")
    drape_r.only({"seed_mm"})
    seed = drape_r.point(drape_r.data["seed_mm"], "seed_mm") if "seed_mm" in drape_r.data else None

    material = _dataclass_section(top.sub("material"), Material)
    process = _dataclass_section(top.sub("process"), Process)
    expert = _parse_expert(top.sub("expert"))
    name = top.string("name", Path(source).stem if source != "<job>" else "job")
    plies: tuple[LaminatePly, ...] = ()
    if laminate:
        plies = _parse_plies(top, ply_r.data, material)
        ply = plies[0].ply
    return Job(name, mold, ply, seed, material, process, expert, source, plies)


_PLY_KEYS = ("width_mm", "length_mm", "link_mm", "fiber_angle_deg")
#: The keys of one entry of ``plies``.
LAMINATE_PLY_KEYS = (*_PLY_KEYS, "polygon_mm", "thickness_mm", "expert")
#: At most this many plies in one laminate job.
MAX_PLIES = 200


def _parse_ply(r: _Reader, defaults: dict) -> PlySpec:
    """A rectangular ply from ``r``'s keys, falling back on ``defaults`` (the job's 'ply')."""
    data = {**defaults, **r.data}
    lr = _Reader(r.doc, data, r.path)
    link = lr.number("link_mm", 2.0, 200.0)
    width = lr.number("width_mm", 2 * link, 5000.0)
    length = lr.number("length_mm", 2 * link, 5000.0)
    for k, v in (("width_mm", width), ("length_mm", length)):
        n = v / link
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise lr.fail(
                k,
                f"'{lr.key(k)}' = {v:g} is not a whole number of links of {link:g} mm "
                f"({n:.3f}); use {round(n) * link:g}",
            )
        if round(n) + 1 > 250:
            raise lr.fail(k, f"'{lr.key(k)}' gives {round(n) + 1} nodes; at most 250 per side")
    angle = lr.number("fiber_angle_deg", -90.0, 90.0, 0.0)
    return PlySpec(width * 1e-3, length * 1e-3, link * 1e-3, math.radians(angle))


def _segments_cross(a, b, c, d) -> bool:
    """Whether segments ab and cd cross at a point inside both (not at shared ends)."""

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2 = orient(c, d, a), orient(c, d, b)
    d3, d4 = orient(a, b, c), orient(a, b, d)
    return d1 * d2 < 0 and d3 * d4 < 0


def _parse_outline(r: _Reader, defaults: dict) -> tuple[PlySpec, tuple]:
    """A polygon ply: its outline (m) and the fibre-aligned net of whole links covering it."""
    for k in ("width_mm", "length_mm"):
        if k in r.data:
            raise r.fail(k, f"'{r.key(k)}' and '{r.key('polygon_mm')}' exclude each other; "
                            "give a rectangle or a polygon")  # fmt: skip
    pts = r.data["polygon_mm"]
    if not isinstance(pts, list) or len(pts) < 3:
        raise r.fail("polygon_mm", f"'{r.key('polygon_mm')}' needs at least 3 points [x, y]")
    poly = tuple(r.point(p, "polygon_mm") for p in pts)
    n = len(poly)
    area = 0.5 * sum(
        poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n)
    )
    if abs(area) < 1e-6:  # 1 cm^2
        raise r.fail("polygon_mm", f"'{r.key('polygon_mm')}' encloses no area")
    for i in range(n):
        for j in range(i + 1, n):
            if j in (i, (i + 1) % n) or i == (j + 1) % n:
                continue
            if _segments_cross(poly[i], poly[(i + 1) % n], poly[j], poly[(j + 1) % n]):
                key = r.key("polygon_mm")
                raise r.fail(
                    "polygon_mm",
                    f"'{key}' crosses itself (edges {i + 1} and {j + 1}); list its corners "
                    "in order",
                )
    data = {**defaults, **r.data}
    lr = _Reader(r.doc, data, r.path)
    link = lr.number("link_mm", 2.0, 200.0) * 1e-3
    angle = math.radians(lr.number("fiber_angle_deg", -90.0, 90.0, 0.0))
    c, s = math.cos(angle), math.sin(angle)
    # The net is centred on the seed, so it reaches as far each way as the outline does.
    half_cols = max(math.ceil(abs(x * c + y * s) / link - 1e-9) for x, y in poly)
    half_rows = max(math.ceil(abs(-x * s + y * c) / link - 1e-9) for x, y in poly)
    if 2 * max(half_cols, half_rows) + 1 > 250:
        raise r.fail("polygon_mm", f"'{r.key('polygon_mm')}' needs more than 250 nodes a "
                                   "side at this link; use a longer link_mm")  # fmt: skip
    ply = PlySpec(2 * max(half_cols, 1) * link, 2 * max(half_rows, 1) * link, link, angle)
    return ply, poly


def _parse_plies(top: _Reader, defaults: dict, material: Material) -> tuple[LaminatePly, ...]:
    items = top.data["plies"]
    if not isinstance(items, list) or not items:
        raise top.fail("plies", "'plies' must be a list of plies, e.g. [{fiber_angle_deg: 0}]")
    if len(items) > MAX_PLIES:
        raise top.fail("plies", f"'plies' lists {len(items)} plies; at most {MAX_PLIES}")
    out = []
    for i, item in enumerate(items):
        r = _Reader(top.doc, item, f"plies[{i}]")
        r.only(set(LAMINATE_PLY_KEYS))
        outline = None
        if "polygon_mm" in r.data:
            ply, outline = _parse_outline(r, defaults)
            where = top.doc.where(r.key("polygon_mm"))
        else:
            ply = _parse_ply(r, defaults)
            k = next((k for k in ("width_mm", "length_mm") if k in r.data), None)
            where = top.doc.where(r.key(k) if k else r.path)
        thickness = r.number("thickness_mm", 0.01, 10.0, material.thickness_m * 1e3) * 1e-3
        expert = _parse_expert(r.sub("expert")) if "expert" in r.data else None
        out.append(LaminatePly(ply, thickness, outline, expert, where))
    return tuple(out)


def _parse_expert(r: _Reader) -> ExpertSpec:
    r.only({"stages", "band_origin", "partition", "grasp_edges", "drape_paths"})
    origin = r.string("band_origin", "seed")
    if origin not in ("seed", "partition"):
        raise r.fail("band_origin", f"'expert.band_origin' = '{origin}'; use seed or partition")
    n_stages = None
    polygons = None
    if "stages" in r.data:
        st = r.data["stages"]
        if isinstance(st, int) and not isinstance(st, bool):
            n_stages = int(r.number("stages", 1, 200))
        elif isinstance(st, list) and st:
            polys = []
            for i, item in enumerate(st):
                item_r = _Reader(r.doc, item, f"{r.key('stages')}[{i}]")
                item_r.only({"polygon_mm"})
                pts = item_r.data.get("polygon_mm")
                if not isinstance(pts, list) or len(pts) < 3:
                    raise item_r.fail("polygon_mm", "a stage polygon needs at least 3 points")
                polys.append(tuple(item_r.point(p, "polygon_mm") for p in pts))
            polygons = tuple(polys)
        else:
            raise r.fail(
                "stages",
                "'expert.stages' must be a number of stages or a list of {polygon_mm: [...]}",
            )
    line = None
    if "partition" in r.data:
        pr = r.sub("partition")
        pr.only({"line_mm"})
        pts = pr.data.get("line_mm")
        if not isinstance(pts, list) or len(pts) != 2:
            raise pr.fail(
                "line_mm", "'expert.partition.line_mm' must be two points [[x, y], [x, y]]"
            )
        a, b = pr.point(pts[0], "line_mm"), pr.point(pts[1], "line_mm")
        if math.dist(a, b) < 1e-3:
            raise pr.fail("line_mm", "the partition line's two points coincide")
        line = (a, b)
    edges = None
    if "grasp_edges" in r.data:
        er = r.sub("grasp_edges")
        er.only(set(ROBOTS))
        edges = {}
        for robot, value in er.data.items():
            if not isinstance(value, list) or not value or not all(v in EDGES for v in value):
                raise er.fail(
                    robot, f"'expert.grasp_edges.{robot}' must be a list of: {', '.join(EDGES)}"
                )
            edges[robot] = tuple(value)
    paths = None
    if "drape_paths" in r.data:
        dp = r.data["drape_paths"]
        if not isinstance(dp, list) or not dp:
            raise r.fail("drape_paths", "'expert.drape_paths' must be a list (one per stage)")
        stages = []
        for i, strokes in enumerate(dp):
            key = f"drape_paths[{i}]"
            if not isinstance(strokes, list) or not strokes:
                raise r.fail(key, f"'expert.{key}' must be a list of {{start_mm, end_mm}}")
            out = []
            for j, s in enumerate(strokes):
                sr = _Reader(r.doc, s, f"{r.key(key)}[{j}]")
                sr.only({"start_mm", "end_mm"})
                for need in ("start_mm", "end_mm"):
                    if need not in sr.data:
                        raise JobError(f"{r.doc.where(sr.path)}: missing key '{sr.key(need)}'")
                out.append(
                    StrokeSpec(
                        sr.point(sr.data["start_mm"], "start_mm"),
                        sr.point(sr.data["end_mm"], "end_mm"),
                    )
                )
            stages.append(tuple(out))
        paths = tuple(stages)
    if polygons is not None and paths is not None and len(paths) != len(polygons):
        raise r.fail(
            "drape_paths",
            f"'expert.drape_paths' has {len(paths)} stages but 'expert.stages' has "
            f"{len(polygons)}; give one list of strokes per stage",
        )
    if n_stages is not None and paths is not None and len(paths) != n_stages:
        raise r.fail(
            "drape_paths",
            f"'expert.drape_paths' has {len(paths)} stages but 'expert.stages' is {n_stages}",
        )
    return ExpertSpec(n_stages, origin, polygons, line, edges, paths)


def load_job(path: str | Path) -> Job:
    """Read and parse a job file.

    Raises:
        JobError: the file is missing or unreadable, or see :func:`parse_job`.
    """
    p = Path(path)
    if not p.is_file():
        raise JobError(f"job file '{p}' not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise JobError(f"cannot read job file '{p}': {exc}") from None
    return parse_job(text, str(p), p.parent)


def builtin_job(name: str) -> Job:
    """The default job of a built-in mold: the paper's link length and stage count."""
    from plans.mold import builtin  # validates the name with the list of choices

    mold = builtin(name)
    spec = builtin_molds.SPECS[mold.name]
    nx, ny = spec.ply_links
    ply = PlySpec(nx * spec.link, ny * spec.link, spec.link)
    return Job(
        name=f"mold-{mold.name}",
        mold=MoldSpec(builtin=mold.name),
        ply=ply,
        expert=ExpertSpec(n_stages=spec.stages),
        source=f"builtin:{mold.name}",
    )
