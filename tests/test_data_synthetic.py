"""Synthetic scenes through the real readers, preparation and supervision (small, tmp_path)."""
from pathlib import Path

import numpy as np
import pytest

from a2si_core.data import synthetic
from a2si_core.data.fragments import image_fragment_overlap, fuse_fragment
from a2si_core.data.prepare import PairDataset, load_manifest, prepare
from a2si_core.data.readers import open_reader
from a2si_core.data.supervision import gt_correspondences
from a2si_core.geometry import (backproject_depth, invert_transform, is_rigid, project,
                                transform_points)

FRAMES, FRAG = 30, 10          # 3 fragments of 10 frames, one image every 10 frames


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    s7 = synthetic.make_scene(root / "7s", "7scenes", seed=3, frames=FRAMES, noise=False,
                              split="train")
    v2 = synthetic.make_scene(root / "v2", "rgbdv2", seed=4, frames=FRAMES, scene=11, noise=False)
    return {"7scenes": s7, "rgbdv2": v2}


@pytest.mark.parametrize("dataset", ["7scenes", "rgbdv2"])
def test_depth_reprojects_onto_the_surfaces(scenes, dataset):
    scene = scenes[dataset]
    seqs = list(open_reader(dataset, scene.root).sequences())
    assert len(seqs) == 1 and len(seqs[0].frames) == FRAMES
    unit = 1e-3 if dataset == "7scenes" else 1e-4
    frames = seqs[0].frames
    for f in (frames[0], frames[FRAMES - 1]):
        np.testing.assert_allclose(f.T_world_from_cam, scene.T_world_from_cam[f.index], atol=1e-9)
        pts, _ = backproject_depth(f.load_depth(), f.K, stride=3)
        dist = scene.surface_distance(transform_points(f.T_world_from_cam, pts))
        # only the depth quantisation (half a unit along the ray) and float32 ray casting remain
        assert np.max(dist) < 0.75 * unit + 2e-5, np.max(dist)
        assert np.median(dist) < 0.3 * unit + 1e-5
    # and frame i's depth lands on frame i+1's depth
    a, b = frames[5], frames[6]
    pa, _ = backproject_depth(a.load_depth(), a.K, stride=4)
    uv, z = project(b.K, transform_points(invert_transform(b.T_world_from_cam) @ a.T_world_from_cam, pa))
    ui = np.round(uv).astype(int)
    ok = (ui[:, 0] >= 0) & (ui[:, 0] < 640) & (ui[:, 1] >= 0) & (ui[:, 1] < 480)
    zb = b.load_depth()[ui[ok, 1], ui[ok, 0]]
    assert np.median(np.abs(zb - z[ok])) < 2e-3
    if dataset == "rgbdv2":
        np.testing.assert_allclose(frames[0].T_world_from_cam, np.eye(4), atol=1e-9)
        assert frames[0].load_color().std() > 20          # textured, not blank


def test_seven_scenes_split_file_written(scenes):
    root = scenes["7scenes"].root
    assert (root / "synth" / "TrainSplit.txt").read_text().split() == ["sequence1"]
    assert [s.name for s in open_reader("7scenes", root, split="train").sequences()] == ["seq-01"]
    assert list(open_reader("7scenes", root, split="test").sequences()) == []


@pytest.mark.parametrize("dataset", ["7scenes", "rgbdv2"])
def test_prepare_pairs_overlaps_and_resume(scenes, dataset, tmp_path):
    root, out = scenes[dataset].root, tmp_path / "prep"
    stats = prepare(dataset, root, out, fragment_frames=FRAG, image_stride=FRAG, progress=False)
    assert stats["fragments_built"] == FRAMES // FRAG and stats["sequences_computed"] == 1
    manifest, _ = load_manifest(out)
    pairs = manifest["pairs"]
    min_ov = 0.5 if dataset == "7scenes" else 0.3
    assert manifest["settings"]["min_overlap"] == min_ov
    assert all(p["overlap"] >= min_ov and is_rigid(np.array(p["T_cam_from_cloud"]), 1e-9)
               for p in pairs)
    own = {p["image_index"]: p["overlap"] for p in pairs
           if p["fragment"]["start"] == p["image_index"]}
    assert sorted(own) == [0, 10, 20] and min(own.values()) > 0.97   # an image inside its window
    # the manifest's overlaps equal an independent recomputation, and pairs are complete
    seq = next(open_reader(dataset, root).sequences())
    frags = [fuse_fragment(seq.frames[i:i + FRAG]) for i in range(0, FRAMES, FRAG)]
    expected = {(im.index, fr.start): image_fragment_overlap(im, fr)
                for im in seq.frames[::FRAG] for fr in frags}
    got = {(p["image_index"], p["fragment"]["start"]): p["overlap"] for p in pairs}
    assert set(got) == {k for k, v in expected.items() if v >= min_ov}
    for k, v in got.items():
        assert v == pytest.approx(expected[k], abs=1e-9)
    if dataset == "rgbdv2":
        assert {p["split"] for p in pairs} == {"test"}            # scene 11
        assert len(PairDataset(out, split="train")) == 0 and len(PairDataset(out, split="test")) == len(pairs)
    # resumable: the second run does no work and leaves the same manifest
    before = (out / "manifest.json").read_text()
    again = prepare(dataset, root, out, fragment_frames=FRAG, image_stride=FRAG, progress=False)
    assert again["fragments_built"] == 0 and again["sequences_computed"] == 0
    assert again["sequences_reused"] == 1 and (out / "manifest.json").read_text() == before
    # a removed fragment is rebuilt, nothing else
    (out / pairs[0]["cloud"]).unlink()
    third = prepare(dataset, root, out, fragment_frames=FRAG, image_stride=FRAG, progress=False)
    assert third["fragments_built"] == 1 and third["fragments_reused"] == FRAMES // FRAG - 1
    with pytest.raises(ValueError):
        prepare(dataset, root, out, fragment_frames=FRAG, voxel_size=0.05, progress=False)


def test_pair_dataset_raw_equals_prepared_and_gt_correspondences(scenes, tmp_path):
    root = scenes["7scenes"].root
    prepare("7scenes", root, tmp_path / "p", fragment_frames=FRAG, image_stride=FRAG,
            progress=False)
    prepared = PairDataset(tmp_path / "p" / "manifest.json")
    raw = PairDataset(root, dataset="7scenes", fragment_frames=FRAG, image_stride=FRAG,
                      progress=False)
    assert [p["name"] for p in raw.pairs] == [p["name"] for p in prepared.pairs]
    a, b = prepared[1], raw[1]
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)     # same voxels, same order
    np.testing.assert_allclose(a.T_cam_from_cloud, b.T_cam_from_cloud, atol=1e-12)
    assert a.image.shape == (480, 640, 3) and a.depth.dtype == np.float32 and a.points.dtype == np.float32
    assert len(PairDataset(tmp_path / "p", frames=range(0, 20))) < len(prepared)
    with pytest.raises(ValueError):
        PairDataset(tmp_path / "p", image_stride=5)

    pix, idx = gt_correspondences(a.depth, a.K, a.points, a.T_cam_from_cloud)
    assert len(pix) > 0.2 * len(a.points)
    assert len(np.unique(idx)) == len(idx)
    assert len(np.unique(pix[:, 1] * 640 + pix[:, 0])) == len(pix)          # mutual: one-to-one
    cam = transform_points(a.T_cam_from_cloud, a.points[idx].astype(np.float64))
    z = a.depth[pix[:, 1], pix[:, 0]]
    back = np.stack([(pix[:, 0] - a.K[0, 2]) * z / a.K[0, 0], (pix[:, 1] - a.K[1, 2]) * z / a.K[1, 1], z], 1)
    assert np.linalg.norm(back - cam, axis=1).max() < 0.0375
    uv, _ = project(a.K, cam)
    assert np.linalg.norm(uv - pix, axis=1).max() < 8.0
    # a wrong pose (15 cm along the optical axis) loses most of them
    T_bad = a.T_cam_from_cloud.copy()
    T_bad[:3, 3] += [0, 0, 0.15]
    assert len(gt_correspondences(a.depth, a.K, a.points, T_bad)[0]) < 0.2 * len(pix)


def test_synth_deterministic_by_seed(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        assert synthetic.main(["--layout", "rgbdv2", "--seed", str(seed), "--frames", "2",
                               "--out", str(tmp_path / name)]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    # 2 x (color, depth), pose, ply, and the completion marker written last
    assert len(files) == 7 and Path("pc/01.a2si-synth.json") in files
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    color = "imgs/scene_01/00000-color.png"
    assert (tmp_path / "a" / color).read_bytes() != (tmp_path / "c" / color).read_bytes()
    # A rerun with fewer frames leaves no frame of the longer run behind; frame 0 is the same.
    assert synthetic.main(["--layout", "rgbdv2", "--seed", "7", "--frames", "1", "--quiet",
                           "--out", str(tmp_path / "a")]) == 0
    assert sorted(p.name for p in (tmp_path / "a" / "imgs" / "scene_01").iterdir()) == [
        "00000-color.png", "00000-depth.png"]
    assert (tmp_path / "a" / color).read_bytes() == (tmp_path / "b" / color).read_bytes()
    assert len((tmp_path / "a" / "pc" / "01.pose").read_text().splitlines()) == 1


def test_noise_model_matches_kinect_sigma():
    rng = np.random.default_rng(0)
    depth = np.full((200, 200), 2.0)
    noisy = synthetic.kinect_depth_noise(depth, np.ones_like(depth), rng)
    valid = noisy > 0
    assert 0.99 < valid.mean() < 1.0
    assert np.std(noisy[valid] - 2.0) == pytest.approx(0.0012 + 0.0019 * 1.6 ** 2, rel=0.05)
    far = synthetic.kinect_depth_noise(np.full((10, 10), 5.0), np.ones((10, 10)), rng)
    assert np.all(far == 0)                                  # beyond the Kinect range
    grazing = synthetic.kinect_depth_noise(depth, np.full_like(depth, 0.01), rng)
    assert np.all(grazing == 0)
