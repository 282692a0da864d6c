"""TrainingMix: novel views and map crops as training pairs, seeded; a2si-train smoke runs."""
import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from _train import TINY_OVERRIDES
from _views import synthetic_sequence
from a2si_core.data.photometric import PhotometricConfig
from a2si_core.data.prepare import PairDataset, prepare
from a2si_core.data.readers import open_reader
from a2si_core.data.supervision import gt_correspondences
from a2si_core.data.training_mix import MixConfig, SceneMaps, TrainingMix
from a2si_core.geometry import invert_transform, rotation_error_deg, transform_points
from a2si_core.data.sources import open_frames
from a2si_core.train.train import TrainConfig, main as train_main, mix_config

FRAGMENT_FRAMES = 5
IMAGE_STRIDE = 3


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """(raw root, sequence, base pairs) of a 12-frame exact synthetic sequence."""
    scene, seq = synthetic_sequence(tmp_path_factory.mktemp("synth"))
    root = scene.root
    base = PairDataset(root, dataset="7scenes", fragment_frames=FRAGMENT_FRAMES,
                       image_stride=IMAGE_STRIDE, progress=False)
    assert len(base) >= 4
    return root, seq, base


def _mix(source, tmp_path, **cfg) -> TrainingMix:
    root, _, base = source
    mix_cfg = MixConfig(**cfg)
    maps = SceneMaps(root, open_reader("7scenes", root).sequences(), mix_cfg, tmp_path)
    return TrainingMix(base, maps, mix_cfg, seed=0)


def _gt_pairs(s) -> int:
    pixels, _ = gt_correspondences(s.depth, s.K, s.points, s.T_cam_from_cloud, pixel_stride=8)
    return len(pixels)


def test_all_off_is_the_base_data(source, tmp_path):
    mix = _mix(source, tmp_path)
    base = source[2]
    for i in range(len(base)):
        a, b = mix[i], base[i]
        assert a.name == b.name and np.array_equal(a.image, b.image)
        assert np.array_equal(a.points, b.points)
    assert mix_config(TrainConfig()) is None        # a2si-train's defaults wrap nothing


def test_novel_views_carry_their_ground_truth(source, tmp_path):
    mix = _mix(source, tmp_path, novel_views=1.0)
    _, seq, base = source
    poses = {f.index: f.T_world_from_cam for f in seq.frames}
    for i in range(len(base)):
        s, b = mix[i], base[i]
        assert s.name == b.name + "+novel"
        assert np.array_equal(s.points, b.points)             # still the fragment
        assert not np.allclose(s.T_cam_from_cloud, b.T_cam_from_cloud)
        assert s.overlap >= mix.cfg.min_overlap
        # the rendered depth supervises: GT pairs with the new pose, far fewer with the old
        assert _gt_pairs(s) > 100
        wrong = _gt_pairs(dataclasses.replace(s, T_cam_from_cloud=b.T_cam_from_cloud))
        assert wrong < 0.5 * _gt_pairs(s)
        # the image changed with the pose; the map holds only the reader's frames
        assert not np.array_equal(s.image, b.image)
        assert s.image_index in poses


def test_map_crops_are_in_their_priors_camera_frame(source, tmp_path):
    """As the node registers a crop: map points moved into the frame of the prior the crop was
    cut at (near the camera, not the truth), with the GT pose from that frame."""
    mix = _mix(source, tmp_path, map_crops=1.0)
    _, seq, base = source
    poses = {f.index: f.T_world_from_cam for f in seq.frames}
    seqmap = mix.maps.get(seq.scene, seq.name)
    for i in range(len(base)):
        s, b = mix[i], base[i]
        assert s.name == b.name + "+map" and s.fragment_frames is None
        assert np.array_equal(s.image, b.image)               # the real image
        T_prior_from_cam = invert_transform(s.T_cam_from_cloud)
        dt = np.linalg.norm(T_prior_from_cam[:3, 3])
        dr = rotation_error_deg(T_prior_from_cam[:3, :3], np.eye(3))
        assert 0 < dt <= 0.1 + 1e-9 and dr <= 5.0 + 1e-6      # the crop's prior error
        in_map = transform_points(poses[b.image_index] @ s.T_cam_from_cloud,
                                  s.points.astype(np.float64))
        dist, _ = cKDTree(seqmap.map_points).query(in_map)
        assert dist.max() < 1e-5                               # map points, moved rigidly
        assert _gt_pairs(s) > 100 and s.overlap > 0.8


def test_the_mix_is_seeded_by_epoch_and_index(source, tmp_path):
    cfg = dict(novel_views=0.5, map_crops=0.5, photometric=PhotometricConfig())
    a, b = _mix(source, tmp_path, **cfg), _mix(source, tmp_path, **cfg)
    first = [a[i] for i in range(len(a))]
    for i in (0, len(a) - 1):
        x, y = first[i], b[i]
        assert x.name == y.name and np.array_equal(x.image, y.image)
        assert np.array_equal(x.points, y.points)
        assert np.array_equal(x.T_cam_from_cloud, y.T_cam_from_cloud)
    a.set_epoch(1)
    later = [a[i] for i in range(len(a))]
    # another epoch draws other samples; each mixes the four kinds
    assert any(not np.array_equal(x.image, y.image) for x, y in zip(first, later))
    names = [s.name for s in first + later]
    assert {"+novel" in n for n in names} == {True, False}
    assert {"+map" in n for n in names} == {True, False}
    with pytest.raises(ValueError, match="novel_views"):
        MixConfig(novel_views=1.5)


@pytest.fixture(scope="module")
def manifest(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared")
    prepare("7scenes", source[0], out, fragment_frames=FRAGMENT_FRAMES, image_stride=IMAGE_STRIDE,
            progress=False)
    return out


def test_maps_of_a_manifest_use_only_the_frames_its_pairs_span(manifest, source):
    """12 frames prepared as windows 0-4 and 5-9: frames 10-11 are in no pair, so in no map."""
    root, seqs = open_frames(str(manifest), "all", None)
    assert root == source[0].resolve() and len(seqs) == 1
    assert [f.index for f in seqs[0].frames] == list(range(10))
    _, seqs = open_frames(str(manifest), "all", "0:5")
    assert [f.index for f in seqs[0].frames] == list(range(5))
    _, seqs = open_frames(f"7scenes:{source[0]}", "all", None)     # a raw root: all of it
    assert len(seqs[0].frames) == 12


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")          # runs share RUNS/prepared (the map cache)


@pytest.mark.parametrize("option, key, value, tag", [
    (["--novel-views", "1"], "novel_views", 1.0, "+novel"),
    (["--map-crops", "1"], "map_crops", 1.0, "+map"),
    (["--photometric"], "photometric", True, None),
])
def test_training_smoke_with_each_new_input(manifest, runs, option, key, value, tag, capsys):
    torch.set_num_threads(1)
    run = runs / key
    args = ["--run-dir", str(run), "--data", str(manifest), "--epochs", "1",
            "--iters-per-epoch", "2", "--no-epoch-checkpoints", "--quiet", *option]
    for item in TINY_OVERRIDES:
        args += ["--set", item]
    assert train_main(args) == 0
    config = json.loads((run / "train_config.json").read_text())
    assert config[key] == value
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 2
    assert all(np.isfinite(r["loss"]) and r["gt_pairs"] > 0 for r in records)
    if tag is not None:
        assert all(r["pair"].endswith(tag) for r in records)


def test_bad_fractions_are_refused_before_training(manifest, tmp_path, capsys):
    assert train_main(["--run-dir", str(tmp_path / "bad"), "--data", str(manifest),
                       "--map-crops", "-0.2"]) == 2
    assert "map_crops must lie in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
