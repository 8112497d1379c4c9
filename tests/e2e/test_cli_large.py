import json
import re

import trimesh

from cell.cli import main


def test_place_refuses_an_unreachable_mold_at_once(capsys, tmp_path):
    # A 1.3 m plate with a 1.2 m ply: its far corners lie well beyond any base's reach.
    box = trimesh.creation.box(extents=(1300.0, 1300.0, 60.0))
    box.apply_translation((0.0, 0.0, 30.0))
    box.export(tmp_path / "plate.stl")
    job = tmp_path / "job.yaml"
    job.write_text(
        "mold: {file: plate.stl, units: mm, flange_mm: 40}\n"
        "ply: {width_mm: 1200, length_mm: 1200, link_mm: 50}\nexpert: {stages: 3}\n"
    )
    code = main(["place", str(job), "--out", str(tmp_path / "o"), "--json"])
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    mm = float(re.search(r"lies (\d+) mm beyond", err).group(1))
    assert 350 < mm < 550  # far corners ~1.55 m from the best base's shoulder, 1.09 m reach
    assert "smaller ply" in err
    assert not (tmp_path / "o").exists()


def test_bench_large_runs_small(capsys):
    argv = ["bench", "large", "--size", "0.5", "--ply", "0.35", "--link", "50",
            "--unreachable-size", "1.6", "--unreachable-ply", "1.4", "--baseline-size", "0.3",
            "--json"]  # fmt: skip
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refused"] and "beyond" in out["reason"]
    assert out["paths"] > 0 and out["field_voxels"] > 0
    assert out["baseline_max_diff_mm"] <= 5.0 + 1e-3
    for k in ("large_s", "refuse_s", "baseline_voxels_s", "baseline_height_field_s"):
        assert out[k] > 0.0
    assert main(argv[:-1]) == 0
    assert "refuse 1.6 m dome" in capsys.readouterr().out


def test_bench_large_refuses_bad_sizes(capsys):
    assert main(["bench", "large", "--size", "1.0", "--ply", "1.0"]) == 2
    assert "smaller than its mold" in capsys.readouterr().err
