import math
import re
import textwrap

import pytest

from plans.errors import JobError
from plans.job import builtin_job, load_job, parse_job


def parse(text):
    return parse_job(textwrap.dedent(text), "job.yaml")


def test_minimal_job():
    job = parse("""
        mold: {builtin: D}
        ply: {width_mm: 240, length_mm: 180, link_mm: 15}
    """)
    assert job.mold.builtin == "D"
    assert (job.ply.cols, job.ply.rows) == (17, 13)
    assert job.ply.link_m == pytest.approx(0.015)
    assert job.process.drape_force_n == 20.0
    assert job.expert.n_stages is None


def test_full_job_converts_units_once():
    job = parse("""
        name: bracket-ply-3
        mold: {file: molds/bracket.stl, units: mm, flange_mm: 25}
        ply: {width_mm: 375, length_mm: 375, link_mm: 18.75, fiber_angle_deg: 45}
        drape: {seed_mm: [10, -5]}
        material: {areal_mass_kg_m2: 0.4, thickness_mm: 0.3, locking_angle_deg: 50}
        process:
          drape_force_n: 25
          roller_speed_mm_s: 40
          impedance_stiffness_n_m: [3000, 3000, 2000]
          roller_width_mm: 50
        expert:
          stages: 6
          partition: {line_mm: [[0, -200], [0, 200]]}
          grasp_edges: {grasp1: [x_min, y_min], grasp2: [x_max]}
          drape_paths:
            - [{start_mm: [0, 0], end_mm: [50, 0]}]
            - [{start_mm: [0, 0], end_mm: [-50, 0]}]
            - [{start_mm: [0, 0], end_mm: [0, 50]}]
            - [{start_mm: [0, 0], end_mm: [0, -50]}]
            - [{start_mm: [50, 0], end_mm: [100, 0]}]
            - [{start_mm: [-50, 0], end_mm: [-100, 0]}]
    """)
    assert job.name == "bracket-ply-3"
    assert job.mold.flange_m == pytest.approx(0.025)
    assert job.ply.fiber_angle_rad == pytest.approx(math.pi / 4)
    assert job.seed_xy == pytest.approx((0.010, -0.005))
    assert job.material.thickness_m == pytest.approx(0.3e-3)
    assert job.material.locking_angle_rad == pytest.approx(math.radians(50))
    assert job.process.roller_speed_mps == pytest.approx(0.04)
    assert job.process.roller_width_m == pytest.approx(0.05)
    assert job.expert.grasp_edges == {"grasp1": ("x_min", "y_min"), "grasp2": ("x_max",)}
    assert len(job.expert.drape_paths) == 6
    assert job.expert.drape_paths[0][0].end_xy == pytest.approx((0.05, 0.0))


def test_relative_mold_path_is_resolved_against_the_job(tmp_path):
    f = tmp_path / "sub" / "job.yaml"
    f.parent.mkdir()
    f.write_text("mold: {file: m.stl}\nply: {width_mm: 100, length_mm: 100, link_mm: 10}\n")
    assert load_job(f).mold.file == tmp_path / "sub" / "m.stl"


@pytest.mark.parametrize(
    "text, match",
    [
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\ncolour: red\n",
            r"line 3: unknown key 'colour'",
        ),
        (
            "mold: {builtin: D}\nply:\n  width_mm: 240\n  length_mm: 240\n  link_mm: 15\n"
            "  widht_mm: 3\n",
            r"line 6: unknown key 'ply.widht_mm'",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: wide, length_mm: 240, link_mm: 15}\n",
            r"line 2: 'ply.width_mm' must be a number",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "process: {drape_force_n: 45}\n",
            r"line 3: process.drape_force_n = 45 N is out of range",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "process: {roller_speed_mm_s: 80}\n",
            r"roller_speed_mm_s = 80 mm/s is out of range",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "process: {impedance_stiffness_n_m: [1000, 3000, 3000]}\n",
            r"\(x\) = 1000 N/m",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 250, length_mm: 240, link_mm: 15}\n",
            r"not a whole number of links",
        ),
        (
            "mold: {builtin: Q}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            r"line 1: unknown built-in mold 'Q'; choose one of A, B",
        ),
        (
            "mold: {file: m.stl, units: furlong}\n"
            "ply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            r"'mold.units' = 'furlong' is not a unit",
        ),
        (
            "mold: {builtin: D, file: m.stl}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            r"exactly one of 'builtin'",
        ),
        ("ply: {width_mm: 240, length_mm: 240, link_mm: 15}\n", r"missing section 'mold'"),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240}\n",
            r"missing key 'ply.link_mm'",
        ),
        ("mold: {builtin: D\nply: [\n", r"malformed YAML"),
        ("", r"empty"),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "expert: {grasp_edges: {grasp1: [top]}}\n",
            r"must be a list of: x_min",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "expert: {stages: 3, drape_paths: [[{start_mm: [0, 0], end_mm: [1, 1]}]]}\n",
            r"has 1 stages but 'expert.stages' is 3",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "drape: {seed_mm: [0]}\n",
            r"must be a point \[x, y\]",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "material: {areal_mass_kg_m2: -1}\n",
            r"areal_mass_kg_m2 = -1",
        ),
        (
            "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
            "ply: {width_mm: 240, length_mm: 240, link_mm: 15}\n",
            r"given twice",
        ),
    ],
)
def test_bad_jobs_name_key_and_line(text, match):
    with pytest.raises(JobError, match=match):
        parse_job(text, "job.yaml")


def test_missing_job_file(tmp_path):
    with pytest.raises(JobError, match="not found"):
        load_job(tmp_path / "nope.yaml")


def test_builtin_jobs_use_the_papers_link_and_stages():
    expected = {"A": (32, 4), "B": (20, 8), "C": (25, 16), "D": (15, 12), "E": (40, 19)}
    for name, (link_mm, stages) in expected.items():
        job = builtin_job(name)
        assert job.ply.link_m == pytest.approx(link_mm * 1e-3)
        assert job.expert.n_stages == stages


def test_the_documented_full_job_parses():
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "docs" / "job.md").read_text()
    block = doc.split("## A full job", 1)[1].split("```yaml", 1)[1].split("```", 1)[0]
    job = parse_job(block, "docs/job.md")
    assert job.name == "bracket-ply-3"
    assert job.expert.n_stages == 6 and len(job.expert.drape_paths) == 6
    assert job.process.impedance_stiffness_n_m == (3000.0, 3000.0, 2000.0)


def test_the_documented_full_job_drapes_on_a_builtin():
    from pathlib import Path

    from plans.drape.result import drape_job

    doc = (Path(__file__).parents[2] / "docs" / "job.md").read_text()
    block = doc.split("## A full job", 1)[1].split("```yaml", 1)[1].split("```", 1)[0]
    block = block.replace("file: molds/bracket.stl", "builtin: C")
    block = "\n".join(
        line for line in block.splitlines() if not line.startswith(("  units:", "  flange_mm:"))
    )
    job = parse_job(block, "docs/job.md")
    mold, res = drape_job(job)
    assert res.expert.automatic == ("stages",)  # a count: the bands are still generated
    assert {p.stage for p in res.paths} == set(range(1, 7))
    assert {g.edge for g in res.expert.grasp_points_of(1)} <= {"x_max", "y_min", "y_max"}


def test_material_angles_are_written_in_degrees():
    text = (
        "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
        "material: {bend_smoothing_deg: 3.0}\n"
    )
    job = parse_job(text, "job.yaml")
    assert job.material.bend_smoothing_rad == pytest.approx(math.radians(3.0))
    with pytest.raises(JobError, match=r"bend_smoothing_deg = 60 deg is out of range"):
        parse_job(text.replace("3.0", "60"), "job.yaml")


# --- laminates ------------------------------------------------------------------------------
LAMINATE = """
    mold: {builtin: D}
    ply: {width_mm: 150, length_mm: 150, link_mm: 15}
    material: {thickness_mm: 0.3}
    expert: {stages: 3}
    plies:
      - {fiber_angle_deg: 0, thickness_mm: 0.5}
      - {fiber_angle_deg: 45, width_mm: 120, length_mm: 90, expert: {stages: 2}}
      - {polygon_mm: [[-60, -60], [60, -60], [0, 70]], fiber_angle_deg: -45}
"""


def test_a_laminate_lists_its_plies_each_on_the_stack_below():
    job = parse(LAMINATE)
    assert job.is_laminate and len(job.plies) == 3 and job.ply == job.plies[0].ply
    first, second, third = (job.ply_job(k) for k in range(3))
    assert (first.mold.offset_m, second.mold.offset_m) == (0.0, pytest.approx(0.5e-3))
    # The material's thickness is the default: 0.5 + 0.3 mm below the third ply.
    assert third.mold.offset_m == pytest.approx(0.8e-3)
    assert second.ply.fiber_angle_rad == pytest.approx(math.radians(45))
    assert (second.ply.width_m, second.ply.length_m) == (pytest.approx(0.12), pytest.approx(0.09))
    assert second.expert.n_stages == 2 and first.expert.n_stages == 3  # its own, or the job's
    assert not first.is_laminate and first.ply_index == 0 and first.name == "job-ply01"
    # The polygon's net covers it about the seed, along the fibres, in whole links.
    assert job.plies[2].outline_xy[2] == (0.0, pytest.approx(0.07))
    assert third.ply.cols % 2 == 1 and third.ply.rows % 2 == 1
    assert "line 8" in job.plies[1].where and "line 9" in job.plies[2].where


def test_a_single_ply_job_is_not_a_laminate():
    job = parse("""
        mold: {builtin: D}
        ply: {width_mm: 240, length_mm: 180, link_mm: 15}
    """)
    assert not job.is_laminate and job.plies == () and job.ply_index is None
    assert job.mold.offset_m == 0.0


@pytest.mark.parametrize(
    "entry, message",
    [
        ("{fiber_angle_deg: 0, colour: red}", "line 4: unknown key 'plies[0].colour'"),
        ("{fiber_angle_deg: 95}", "line 4: 'plies[0].fiber_angle_deg' = 95 is out of range"),
        ("{fiber_angle_deg: -91}", "'plies[0].fiber_angle_deg' = -91 is out of range"),
        ("{thickness_mm: 0}", "'plies[0].thickness_mm' = 0 is out of range"),
        ("{width_mm: 100}", "'plies[0].width_mm' = 100 is not a whole number of links"),
        ("{polygon_mm: [[0, 0], [100, 0], [100, 100], [0, -50]]}", "crosses itself"),
        ("{polygon_mm: [[0, 0], [100, 0]]}", "needs at least 3 points"),
        ("{polygon_mm: [[0, 0], [50, 0], [50, 50]], width_mm: 150}", "exclude each other"),
        ("{expert: {stages: 0}}", "'plies[0].expert.stages' = 0 is out of range"),
    ],
)  # fmt: skip
def test_a_bad_ply_is_refused_with_its_key_and_line(entry, message):
    head = "mold: {builtin: D}\nply: {width_mm: 150, length_mm: 150, link_mm: 15}\n"
    text = f"{head}plies:\n  - {entry}\n"
    with pytest.raises(JobError) as err:
        parse_job(text, "job.yaml")
    assert message in str(err.value) and "job.yaml: line 4" in str(err.value), err.value


@pytest.mark.parametrize(
    "text, message",
    [
        ("mold: {builtin: D}\nplies: []\n", "'plies' must be a list of plies"),
        ("mold: {builtin: D}\n", "missing section 'ply' (or 'plies', for a laminate)"),
        ("mold: {builtin: D}\nplies:\n  - {width_mm: 150, length_mm: 150}\n",
         "missing key 'plies[0].link_mm'"),
    ],
)  # fmt: skip
def test_a_bad_laminate_is_refused(text, message):
    with pytest.raises(JobError, match=re.escape(message)):
        parse_job(text, "job.yaml")
