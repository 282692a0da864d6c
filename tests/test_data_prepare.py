"""a2si-prepare on the real 7-Scenes frames in ../shared/data (a 150-frame slice), and the
reproducibility of the fragment fusion it runs."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from a2si_core.data.fragments import VOXEL_SIZE, fuse_fragment, voxel_downsample
from a2si_core.data.prepare import PairDataset, main
from a2si_core.data.readers import open_reader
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
    assert "frame range '9:3' is empty" in capsys.readouterr().err
    # Bad settings are refused before the output folder is touched (no half-made --out).
    raw = tmp_path / "raw" / "scene" / "seq-01"
    raw.mkdir(parents=True)
    for option, value, problem in (("--image-stride", "0", "image_stride must be an integer >= 1"),
                                   ("--voxel-size", "-1", "voxel_size must be a finite number > 0"),
                                   ("--min-overlap", "2", "min_overlap must lie in [0, 1]")):
        assert main(["--dataset", "7scenes", "--root", str(tmp_path / "raw"), "--out",
                     str(tmp_path / "o"), option, value, "--quiet"]) == 2
        assert problem in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_voxel_downsample_centroids_in_voxel_order():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, (5000, 3))
    voxel = 0.05
    out = voxel_downsample(pts, voxel)
    cells = {}
    for p in pts:
        cells.setdefault(tuple(np.floor(p / voxel).astype(int)), []).append(p)
    keys = sorted(cells)                                     # x, then y, then z index
    assert out.dtype == np.float32 and out.shape == (len(keys), 3)
    np.testing.assert_allclose(out, [np.mean(cells[k], axis=0) for k in keys], atol=1e-7)
    assert np.array_equal(voxel_downsample(pts, voxel), out)
    assert voxel_downsample(np.zeros((0, 3)), voxel).shape == (0, 3)
    with pytest.raises(ValueError, match="NaN"):
        voxel_downsample(np.array([[0.0, np.nan, 0.0]]), voxel)
    with pytest.raises(ValueError, match="positive"):
        voxel_downsample(pts, 0.0)


_FUSE_SCRIPT = """
import sys
import numpy as np
from a2si_core.data.fragments import fuse_fragment
from a2si_core.data.readers import open_reader
seq = next(open_reader("7scenes", sys.argv[1], scenes=["redkitchen"], frames=range(25)).sequences())
np.save(sys.argv[2], fuse_fragment(seq.frames).points)
"""


def test_fuse_fragment_is_bit_reproducible(shared_data, tmp_path):
    """The same frames fused twice (and in a fresh process, with fresh Frame objects) give
    identical arrays, so converted bags and prepared datasets are byte-reproducible."""
    root = shared_data / "7scenes"
    frames = next(open_reader("7scenes", root, scenes=["redkitchen"], frames=range(25))
                  .sequences()).frames
    first = fuse_fragment(frames)
    assert first.points.dtype == np.float32 and 10000 < len(first.points) < 60000
    assert np.array_equal(fuse_fragment(frames).points, first.points)
    subprocess.run([sys.executable, "-c", _FUSE_SCRIPT, str(root), str(tmp_path / "p.npy")],
                   check=True, cwd=Path(__file__).resolve().parents[1])
    assert np.array_equal(np.load(tmp_path / "p.npy"), first.points)
    cells = np.floor(first.points.astype(np.float64) / VOXEL_SIZE).astype(np.int64)
    assert len(np.unique(cells, axis=0)) >= 0.999 * len(cells)   # about one point per voxel
