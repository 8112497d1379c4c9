"""``layup plan`` of a laminate: bad plies refused at once, a bundle per ply on its stack, and
the same bundle from a local Dask cluster as from the process pool."""

import json

import numpy as np
import pytest

from cell.cli import main
from plans.mold import builtin
from plans.motion.bundle import load_laminate

#: Two small plies on mold D, the first 2 mm thick so the second's stack is plainly not the mold.
TWO_PLIES = (
    "mold: {builtin: D}\nply: {width_mm: 120, length_mm: 120, link_mm: 15}\n"
    "expert: {stages: 2}\nplies:\n  - {thickness_mm: 2}\n  - {fiber_angle_deg: 0}\n"
)


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "plies, message",
    [
        ("  - {fiber_angle_deg: 0, colour: red}\n", "line 4: unknown key 'plies[0].colour'"),
        ("  - {}\n  - {fiber_angle_deg: 120}\n", "line 5: 'plies[1].fiber_angle_deg' = 120 is out "
                                                  "of range; use -90 to 90"),
        ("  - {}\n  - {width_mm: 240, length_mm: 240, fiber_angle_deg: 45}\n",
         "line 5: ply 2's rectangle (240 x 240 mm at 45 deg) does not fit the drapable area"),
        ("  - {polygon_mm: [[-50, -50], [50, -50], [0, 60]]}\n",
         "line 4: ply 1's polygon outline fits its stack, but it cannot be planned yet"),
        ("  - {}\n  - {polygon_mm: [[-200, -200], [200, -200], [0, 200]]}\n",
         "line 5: ply 2's outline (on a net of 420 x 420 mm at 0 deg) does not fit the"),
    ],
)  # fmt: skip
def test_a_bad_ply_is_one_line_and_nothing_is_written(capsys, tmp_path, plies, message):
    job = tmp_path / "lam.yaml"
    job.write_text("mold: {builtin: D}\nply: {width_mm: 120, length_mm: 120, link_mm: 15}\n"
                   "plies:\n" + plies)  # fmt: skip
    code, out, err = run(capsys, "plan", str(job), "--out", str(tmp_path / "o"))
    assert code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and not out
    assert not (tmp_path / "o").exists()


def test_workers_and_cluster_are_for_laminates(capsys, tmp_path):
    job = tmp_path / "one.yaml"
    job.write_text("mold: {builtin: D}\nply: {width_mm: 120, length_mm: 120, link_mm: 15}\n")
    code, _, err = run(capsys, "plan", str(job), "--workers", "2", "--out", str(tmp_path / "o"))
    assert code == 2 and "plan the plies of a laminate job" in err
    code, _, err = run(capsys, "plan", str(job), "--workers", "0")
    assert code == 2 and "--workers must be at least 1" in err


@pytest.fixture(scope="module")
def laminate(tmp_path_factory):
    """The two-ply job planned on the process pool (2 workers): its job file and bundle."""
    root = tmp_path_factory.mktemp("laminate")
    job = root / "lam.yaml"
    job.write_text(TWO_PLIES)
    assert main(["plan", str(job), "--workers", "2", "--out", str(root / "local")]) == 0
    return job, root / "local"


@pytest.mark.slow
def test_a_laminate_is_a_bundle_per_ply_each_on_its_stack(laminate):
    _, out = laminate
    lam = load_laminate(out)  # every ply's bundle, its job and its stack's hash checked
    man = lam.manifest
    assert man["kind"] == "laminate" and [p["bundle"] for p in man["plies"]] == ["ply-01", "ply-02"]
    assert [p["offset_m"] for p in man["plies"]] == [0.0, 0.002]
    assert man["cycle_time_s"] == pytest.approx(sum(b.manifest["cycle_time_s"] for b in lam.plies))
    assert len({p["seed"] for p in man["plies"]}) == 2
    for p, b in zip(man["plies"], lam.plies, strict=True):
        assert b.manifest["ply"]["index"] == p["index"] and b.manifest["ply"]["seed"] == p["seed"]
        assert b.manifest["job"]["sha256"] == man["job"]["sha256"]
    # The second ply is draped 2 mm off the bare mold, on the first.
    mold = builtin("D")
    for f, off in (("ply-01", 0.0), ("ply-02", 0.002)):
        with np.load(out / f / "drape.npz") as z:
            nodes = z["nodes"].reshape(-1, 3)
        assert np.abs(mold.surface.distance_mold(nodes) - off).max() <= 0.5e-3


def _content(folder):
    """What must not depend on where a ply was planned: all but the time each phase took."""

    def strip(x):
        if isinstance(x, dict):
            return {
                k: strip(v)
                for k, v in x.items()
                if k not in ("planning_s", "planning")
                and not (
                    k.endswith("_s")
                    and "cycle" not in k
                    and "t0" not in k
                    and "t1" not in k
                    and k != "t_s"
                    and k != "duration_s"
                )
            }
        return [strip(v) for v in x] if isinstance(x, list) else x  # fmt: skip

    out = {"laminate.json": strip(json.loads((folder / "laminate.json").read_text()))}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        for f in sorted(sub.iterdir()):
            key = f"{sub.name}/{f.name}"
            if f.suffix == ".json":
                out[key] = strip(json.loads(f.read_text()))
            elif f.suffix == ".npz":
                with np.load(f) as z:
                    out[key] = {k: z[k].tobytes() for k in z.files}
    return out


@pytest.mark.slow
def test_a_local_dask_cluster_plans_the_same_bundle(capsys, laminate, tmp_path):
    pytest.importorskip("distributed")
    job, local = laminate
    code, out, err = run(capsys, "plan", str(job), "--cluster", "auto", "--workers", "2",
                         "--out", str(tmp_path / "dask"), "--json")  # fmt: skip
    assert code == 0, err
    summary = json.loads(out)
    assert summary["planning"]["engine"] == "dask" and summary["plies"] == 2
    assert _content(tmp_path / "dask") == _content(local)


def test_drape_of_a_laminate_drapes_each_ply_on_its_stack(capsys, tmp_path):
    job = tmp_path / "lam.yaml"
    job.write_text(TWO_PLIES)
    code, out, err = run(capsys, "drape", str(job), "--out", str(tmp_path / "d"), "--json")
    assert code == 0, err
    plies = json.loads(out)["plies"]
    assert [p["offset_mm"] for p in plies] == [0.0, pytest.approx(2.0)]
    mold = builtin("D")
    for f, off in (("ply-01", 0.0), ("ply-02", 0.002)):
        assert (tmp_path / "d" / f / "drape.png").is_file()
        with np.load(tmp_path / "d" / f / "drape.npz") as z:
            nodes = z["nodes"].reshape(-1, 3)
        assert np.abs(mold.surface.distance_mold(nodes) - off).max() <= 0.5e-3


def test_the_benchs_laminate_repeats_0_45_m45_90_and_every_ply_fits_its_stack():
    from cell.bench.laminate import laminate_yaml
    from plans.job import parse_job
    from plans.laminate import check_ply_fits

    job = parse_job(laminate_yaml(5), "bench.yaml")
    angles = [round(float(np.degrees(p.ply.fiber_angle_rad))) for p in job.plies]
    assert angles == [0, 45, -45, 90, 0]
    for k in range(4):
        check_ply_fits(job, k)


@pytest.mark.parametrize(
    "argv, message",
    [(["--plies", "0"], "--plies must be at least 1"),
     (["--workers", "1"], "--workers must be at least 2")],
)  # fmt: skip
def test_bench_laminate_refuses_bad_sizes(capsys, argv, message):
    code, out, err = run(capsys, "bench", "laminate", *argv)
    assert code == 2 and message in err and not out
