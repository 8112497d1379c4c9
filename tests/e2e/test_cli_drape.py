import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from cell.cli import main
from plans.mold import builtin


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_molds_lists_builtins(capsys):
    code, out, _ = run(capsys, "molds", "--json")
    assert code == 0
    names = [m["name"] for m in json.loads(out)["molds"]]
    assert names[:6] == list("ABCDEF")


@pytest.mark.parametrize("name", ["A", "B", "C", "D", "E", "F"])
def test_drape_every_builtin(capsys, tmp_path, name):
    code, out, err = run(capsys, "drape", "--mold", name, "--out", str(tmp_path / "o"), "--json")
    assert code == 0, err
    m = json.loads(out)
    for key in (
        "max_shear_deg",
        "mean_shear_deg",
        "max_surface_gap_mm",
        "max_link_error",
        "nodes",
        "stages",
        "grasp_points",
        "drape_paths",
    ):
        assert key in m
    z = np.load(tmp_path / "o" / "drape.npz")
    rows, cols = m["rows"], m["cols"]
    assert z["nodes"].shape == (rows, cols, 3)
    assert z["shear"].shape == (rows - 1, cols - 1)
    assert z["stage"].shape == z["partition"].shape == (rows, cols)
    assert len(z["grasp_xyz"]) == m["grasp_points"]
    assert len(z["path_stage"]) == m["drape_paths"]
    assert (tmp_path / "o" / "drape.png").stat().st_size > 10_000


def test_drape_job_file_with_mesh(capsys, tmp_path):
    verts, faces = builtin("D").mesh_arrays()
    trimesh.Trimesh(verts * 1000, faces).export(tmp_path / "d.stl")
    (tmp_path / "job.yaml").write_text(
        "mold: {file: d.stl, units: mm, flange_mm: 20}\n"
        "ply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
    )
    code, out, err = run(
        capsys, "drape", str(tmp_path / "job.yaml"), "--out", str(tmp_path / "o"), "--json"
    )
    assert code == 0, err
    m = json.loads(out)
    # the same ply on the built-in D gives nearly the same shear
    code, ref, _ = run(capsys, "drape", "--mold", "D", "--out", str(tmp_path / "r"), "--json")
    assert abs(m["max_shear_deg"] - json.loads(ref)["max_shear_deg"]) < 0.3


@pytest.mark.parametrize(
    "job_text, match",
    [
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\nfoo: 1\n",
            "unknown key 'foo'",
        ),
        ("mold: {builtin: D\n", "malformed YAML"),
        (
            "mold: {builtin: X}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            "unknown built-in mold",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 600, length_mm: 600, link_mm: 15}\n",
            "does not fit the drapable area",
        ),
        (
            "mold: {file: missing.stl}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            "not found",
        ),
        (
            "mold: {file: notamesh.stl}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            "cannot read|no triangles",
        ),
        (
            "mold: {file: nan.obj, units: m}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            "non-finite",
        ),
        (
            "mold: {file: d.stl, units: m}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            "check the units",
        ),
    ],
)
def test_bad_input_one_line_exit_2_nothing_written(capsys, tmp_path, job_text, match):
    (tmp_path / "notamesh.stl").write_text("solid nonsense\n this is not an stl\n")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    verts, faces = builtin("D").mesh_arrays()
    trimesh.Trimesh(verts * 1000, faces).export(tmp_path / "d.stl")  # mm, read as m
    job = tmp_path / "job.yaml"
    job.write_text(job_text)
    out_dir = tmp_path / "out"
    code, out, err = run(capsys, "drape", str(job), "--out", str(out_dir))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert __import__("re").search(match, err)
    assert not out_dir.exists()


def test_missing_job_and_unknown_mold_flags(capsys, tmp_path):
    code, _, err = run(capsys, "drape", str(tmp_path / "nope.yaml"))
    assert code == 2 and "not found" in err
    code, _, err = run(capsys, "drape", "--mold", "Q", "--out", str(tmp_path / "o"))
    assert code == 2 and "unknown built-in mold 'Q'" in err
    code, _, err = run(capsys, "drape")
    assert code == 2 and "give a job file or --mold" in err


def test_no_traceback_from_the_real_command(tmp_path):
    job = tmp_path / "bad.yaml"
    job.write_text("mold: {builtin: D}\nply: {width_mm: -5, length_mm: 240, link_mm: 15}\n")
    p = subprocess.run(
        [sys.executable, "-m", "cell.cli", "drape", str(job)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert "'ply.width_mm' = -5 is out of range" in p.stderr
