"""The emulated arms' URDFs: the iiwa 14 of pybullet_data with its tool as fixed extra links.

Writes generated URDFs to a private temporary folder (removed at exit); never into the project.
Tool dimensions come from ``plans.robot.tools``; collision shapes are primitives.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from plans.robot.model import T_LINK7_FLANGE, default_urdf_path
from plans.robot.tools import Gripper, Roller

#: Link names the emulator looks up after loading (the tool's links follow the arm's).
FLANGE_LINK = "flange"
TCP_LINK = "tcp"
ROLLER_LINK = "roller"
FINGER_LINKS = ("finger_left", "finger_right")

_tmpdir: Path | None = None


#: A child process (the render worker) reuses its parent's folder, named in this variable.
SCRATCH_ENV = "LAYUP_SIM_SCRATCH"


def _scratch() -> Path:
    global _tmpdir
    if _tmpdir is None:
        inherited = os.environ.get(SCRATCH_ENV)
        if inherited and Path(inherited).is_dir():
            _tmpdir = Path(inherited)  # the parent removes it
        else:
            _tmpdir = Path(tempfile.mkdtemp(prefix="layup-sim-"))
            atexit.register(shutil.rmtree, _tmpdir, True)
    return _tmpdir


def scratch_dir() -> Path:
    """The process's folder for generated URDFs and meshes."""
    return _scratch()


@dataclass(frozen=True)
class ToolSpec:
    """Which tool an emulated arm carries: ``"roller"``, ``"gripper"`` or ``"none"``."""

    kind: str = "none"
    roller: Roller = Roller()
    gripper: Gripper = Gripper()

    def __post_init__(self) -> None:
        if self.kind not in ("roller", "gripper", "none"):
            raise ValueError(f"tool kind must be roller, gripper or none, got {self.kind!r}")


def _inertial(mass: float, xyz: str = "0 0 0", i: float = 1e-4) -> str:
    return (
        f'<inertial><origin xyz="{xyz}" rpy="0 0 0"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{i:g}" ixy="0" ixz="0" iyy="{i:g}" iyz="0" izz="{i:g}"/></inertial>'
    )


def _box(size: tuple[float, float, float], xyz: str, rgba: str = "0.6 0.6 0.6 1") -> str:
    s = " ".join(f"{v:.6g}" for v in size)
    geo = f'<origin xyz="{xyz}" rpy="0 0 0"/><geometry><box size="{s}"/></geometry>'
    return (
        f'<visual>{geo}<material name="tool"><color rgba="{rgba}"/></material></visual>'
        f"<collision>{geo}</collision>"
    )


def _fixed(name: str, parent: str, child: str, xyz: str) -> str:
    return (
        f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="0 0 0"/></joint>'
    )


def _tool_xml(tool: ToolSpec) -> str:
    z7 = float(T_LINK7_FLANGE[2, 3])
    parts = [
        f'<link name="{FLANGE_LINK}">{_inertial(1e-3)}</link>',
        _fixed("flange_joint", "lbr_iiwa_link_7", FLANGE_LINK, f"0 0 {z7:g}"),
    ]
    if tool.kind == "roller":
        r = tool.roller
        bottom = r.axle_offset_m - r.radius_m - 0.004
        fork_len = max(bottom - 0.01, 0.01)
        fork = _box((0.03, r.width_m + 0.02, fork_len), f"0 0 {0.01 + fork_len / 2:g}")
        parts.append(f'<link name="fork">{_inertial(0.8 * r.mass_kg, f"0 0 {bottom / 2:g}")}'
                     f"{fork}</link>")  # fmt: skip
        parts.append(_fixed("fork_joint", FLANGE_LINK, "fork", "0 0 0"))
        cyl = (
            f'<origin xyz="0 0 0" rpy="1.5707963 0 0"/>'
            f'<geometry><cylinder radius="{r.radius_m:g}" length="{r.width_m:g}"/></geometry>'
        )
        # Contact through one sphere of the roller's radius at the middle of the axle:
        # sphere-triangle contact is exact and smooth, where a cylinder's margin and GJK
        # contact on a faceted mold jitter by newtons. Every triangle inside a sphere's
        # bounding box is tested each step (some 55 on the 1 cm contact mesh), so a row of
        # three cost three times as much for the same summed force (the cover's stiffness
        # is scaled to match, sim.arm.ROLLER_CONTACT_STIFFNESS_N_M).
        balls = (
            f'<collision><origin xyz="0 0 0" rpy="0 0 0"/>'
            f'<geometry><sphere radius="{r.radius_m:g}"/></geometry></collision>'
        )
        parts.append(
            f'<link name="{ROLLER_LINK}">{_inertial(0.2 * r.mass_kg)}'
            f'<visual>{cyl}<material name="roller"><color rgba="0.2 0.2 0.2 1"/></material>'
            f"</visual>{balls}</link>"
        )
        parts.append(_fixed("roller_joint", FLANGE_LINK, ROLLER_LINK, f"0 0 {r.axle_offset_m:g}"))
        tcp_z = r.axle_offset_m + r.radius_m
    elif tool.kind == "gripper":
        g = tool.gripper
        body_len = 0.10
        parts.append(
            f'<link name="gripper_body">{_inertial(0.8 * g.mass_kg, f"0 0 {body_len / 2:g}")}'
            f"{_box((0.06, g.opening_m + 0.04, body_len), f'0 0 {body_len / 2:g}')}</link>"
        )
        parts.append(_fixed("gripper_body_joint", FLANGE_LINK, "gripper_body", "0 0 0"))
        finger_len = g.length_m - body_len
        for side, link in zip((1.0, -1.0), FINGER_LINKS, strict=True):
            y = side * (0.5 * g.opening_m + 0.005)
            parts.append(
                f'<link name="{link}">{_inertial(0.1 * g.mass_kg)}'
                f"{_box((0.02, 0.01, finger_len), '0 0 0')}</link>"
            )
            parts.append(
                _fixed(f"{link}_joint", FLANGE_LINK, link, f"0 {y:g} {body_len + finger_len / 2:g}")
            )
        tcp_z = g.length_m
    else:
        tcp_z = 0.0
    parts.append(f'<link name="{TCP_LINK}">{_inertial(1e-3)}</link>')
    parts.append(_fixed("tcp_joint", FLANGE_LINK, TCP_LINK, f"0 0 {tcp_z:g}"))
    return "\n".join(parts)


def _decimated(src: Path, triangles: int) -> Path:
    """A copy of an OBJ mesh simplified to about ``triangles`` triangles (cached)."""
    out = _scratch() / f"{src.stem}_lod{triangles}.obj"
    if not out.exists():
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(src))
        if len(mesh.triangles) > triangles:
            mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=triangles)
        tmp = out.with_name(out.stem + ".tmp.obj")
        o3d.io.write_triangle_mesh(str(tmp), mesh, write_triangle_uvs=False)
        os.replace(tmp, out)
    return out


def arm_urdf(tool: ToolSpec, visual_triangles: int | None = None) -> str:
    """Write (once per process and tool) the URDF of an iiwa 14 with ``tool``; return its path.

    Args:
        tool: The tool on the flange.
        visual_triangles: Simplify each link's visual mesh to about this many triangles (for
            rendering only; collision meshes are never touched). None keeps the originals.
    """
    key = f"iiwa14_{tool.kind}_{visual_triangles}_{abs(hash(tool)) % 10**8}.urdf"
    path = _scratch() / key
    if path.exists():
        return str(path)
    src = Path(default_urdf_path())
    text = src.read_text()
    meshes = src.parent / "meshes"
    if visual_triangles is not None:
        # Visual meshes are the OBJ files; collision meshes are STL and keep their paths.
        for obj in sorted(meshes.glob("link_*.obj")):
            lod = _decimated(obj, visual_triangles)
            text = text.replace(f'filename="meshes/{obj.name}"', f'filename="{lod}"')
    # The copy lives elsewhere, so its relative mesh paths must point back at pybullet_data.
    text = text.replace('filename="meshes/', f'filename="{meshes}{os.sep}')
    end = text.rindex("</robot>")
    text = text[:end] + _tool_xml(tool) + "\n" + text[end:]
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return str(path)
