import json

from cell.cli import main


def test_capability_build_writes_and_reuses(capsys, tmp_path):
    out = tmp_path / "map.npz"
    assert main(["capability", "build", "--samples", "2e4", "--out", str(out), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["built"] and out.exists() and first["reachable_voxels"] > 0
    assert main(["capability", "build", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert not again["built"] and again["reachable_voxels"] == first["reachable_voxels"]


def test_capability_build_bad_arguments(capsys, tmp_path):
    assert main(["capability", "build", "--samples", "10"]) == 2
    assert "--samples must be" in capsys.readouterr().err
    assert main(["capability", "build", "--out", str(tmp_path / "m.txt")]) == 2
    assert "must end in .npz" in capsys.readouterr().err
