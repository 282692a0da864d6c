"""a2si-prepare on the real 7-Scenes frames in ../shared/data (a 150-frame slice)."""
import json

import numpy as np
import pytest

from a2si_core.data.prepare import PairDataset, main
from a2si_core.data.supervision import gt_correspondences
from a2si_core.geometry import is_rigid


def test_prepare_shared_redkitchen_slice(shared_data, tmp_path, capsys):
    out = tmp_path / "rk"
    args = ["--dataset", "7scenes", "--root", str(shared_data / "7scenes"), "--out", str(out),
            "--scenes", "redkitchen", "--frames", "0:150", "--quiet"]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    pairs = manifest["pairs"]
    # 6 images x 6 fragments at >= 50 % overlap: 28 (every image with its own window and its
    # close neighbours; measured once with these settings)
    assert len(pairs) == 28
    assert manifest["settings"]["min_overlap"] == 0.5 and manifest["settings"]["voxel_size"] == 0.025
    assert len(list((out / "fragments" / "redkitchen" / "seq-01").glob("*.ply"))) == 6
    for p in pairs:
        assert 0.5 <= p["overlap"] <= 1.0 and p["split"] is None
        assert is_rigid(np.array(p["T_cam_from_cloud"]), atol=1e-9)
        assert p["fragment"]["end"] - p["fragment"]["start"] == 24
    own = [p for p in pairs if p["image_index"] == p["fragment"]["start"]]
    assert len(own) == 6 and min(p["overlap"] for p in own) > 0.95
    capsys.readouterr()
    assert main(args) == 0                                   # resumable: no work the second time
    assert "fragments built 0" in capsys.readouterr().out

    ds = PairDataset(out, split="train")                     # no split files: in every split
    s = ds[0]
    assert len(ds) == 28 and s.scene == "redkitchen" and s.points.shape[1] == 3
    assert 10000 < len(s.points) < 60000
    pix, idx = gt_correspondences(s.depth, s.K, s.points, s.T_cam_from_cloud, pixel_stride=2)
    assert len(pix) > 0.2 * len(s.points)
    assert len(PairDataset(out, frames=range(0, 100))) < 28


def test_prepare_reports_bad_input(tmp_path, capsys):
    assert main(["--dataset", "rgbdv2", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    assert "imgs/" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--dataset", "7scenes", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
              "--frames", "9:3"])
