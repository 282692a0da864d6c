"""Point colour: fused into fragments, stored in the prepared PLYs, kept aligned by the training
augmentation, and fed to the KPFCNN with ``point.use_color`` (colour dropout included), while
the default colourless model stays exactly what it was."""
import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from _train import TINY_OVERRIDES, synthetic_pairs
from a2si_core.checkpoint import load_model
from a2si_core.config import apply_overrides, make_config
from a2si_core.data.fragments import fuse_fragment
from a2si_core.data.prepare import PairDataset, prepare, write_cloud
from a2si_core.data.readers import Frame, open_reader
from a2si_core.data.training_mix import MixConfig, SceneMaps, TrainingMix
from a2si_core.geometry import make_transform, project, transform_points
from a2si_core.model.a2si import A2SI, prepare_inputs
from a2si_core.model.point_backbone import KPFCNN, build_point_pyramid
import a2si_core.registrar as registrar_mod
from a2si_core.registrar import DEFAULT_CHECKPOINT, Registrar
from a2si_core.train.evaluate import evaluate_pairs
from a2si_core.train.train import AugmentConfig, TrainConfig, Trainer, augment_pair

COLOR = ["point.use_color=true"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tests/conftest.py


@pytest.fixture(scope="module")
def pair():
    return synthetic_pairs(1, colors=True)[0]


def _tiny(*extra: str):
    return apply_overrides(make_config("live", "M8"), TINY_OVERRIDES + list(extra))


# --------------------------------------------------------------------------------------------
# Fragments and the prepared cache
# --------------------------------------------------------------------------------------------

K_WALL = np.array([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
H, W = 120, 160
BLOCK = 0.2          # metres: colour blocks of the wall, 8 voxels wide
WALL_Z = 2.0
VOXEL = 0.025        # the fragments' voxel


def _wall_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """RGB of the wall z = 2 at (x, y): blocks whose three channels differ (a channel swap or
    a (u, v) swap shows)."""
    i, j = np.floor(x / BLOCK).astype(int), np.floor(y / BLOCK).astype(int)
    return np.stack([40 + 30 * (i % 6), 30 + 40 * (j % 5), 200 - 20 * ((i + 2 * j) % 7)],
                    -1).astype(np.uint8)


def _write_wall_view(stem, x_offset: float, gain: float = 1.0) -> None:
    """``stem``.color.png / .depth.png of a camera at (x_offset, 0, 0) facing the wall; the
    colour image times ``gain`` (another exposure)."""
    vs, us = np.mgrid[0:H, 0:W]
    x = (us - K_WALL[0, 2]) * WALL_Z / K_WALL[0, 0] + x_offset
    y = (vs - K_WALL[1, 2]) * WALL_Z / K_WALL[1, 1]
    rgb = np.clip(np.round(_wall_texture(x, y) * gain), 0, 255).astype(np.uint8)
    cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(f"{stem}.depth.png", np.full((H, W), int(WALL_Z * 1000), np.uint16))


def _wall_frame(tmp_path, name: str, x_offset: float, gain: float = 1.0) -> Frame:
    _write_wall_view(tmp_path / name, x_offset, gain)
    return Frame("s", "seq-01", 0, tmp_path / f"{name}.color.png", tmp_path / f"{name}.depth.png",
                 make_transform(np.eye(3), [x_offset, 0.0, 0.0]), K_WALL, 1e-3)


def _inside_blocks(world: np.ndarray, margin: float = VOXEL) -> np.ndarray:
    """(N,) True where every pixel averaged into a point (all within ``margin`` of it) lies
    inside the point's colour block."""
    off = np.abs(world[:, :2] / BLOCK - np.round(world[:, :2] / BLOCK)) * BLOCK
    return np.all(off > margin, axis=1)


def test_fused_fragment_colours_are_the_image_at_their_pixels(tmp_path):
    frames = [_wall_frame(tmp_path, "a", 0.0), _wall_frame(tmp_path, "b", 0.1)]
    plain = fuse_fragment(frames)
    frag = fuse_fragment(frames, with_colors=True)
    assert plain.colors is None and np.array_equal(frag.points, plain.points)
    assert frag.colors.shape == (len(frag.points), 3) and frag.colors.dtype == np.uint8
    # wall coordinates of every point (the fragment is in the anchor camera's frame, x = 0.1)
    world = transform_points(frag.T_world_from_fragment, frag.points.astype(np.float64))
    inside = _inside_blocks(world)
    assert inside.mean() > 0.5
    assert np.array_equal(frag.colors[inside], _wall_texture(world[inside, 0], world[inside, 1]))
    # pixels seen by both cameras average their two colours (here: two exposures)
    both = fuse_fragment([_wall_frame(tmp_path, "c", 0.0),
                          _wall_frame(tmp_path, "d", 0.0, gain=0.5)], with_colors=True)
    world = both.points.astype(np.float64)
    inside = _inside_blocks(world)
    full = _wall_texture(world[inside, 0], world[inside, 1]).astype(np.float64)
    mean = (full + np.round(full * 0.5)) / 2
    assert np.abs(both.colors[inside] - mean).max() <= 0.5


def test_real_fragment_colours_follow_the_registered_depth(shared_data):
    # 7-Scenes depth comes from another camera and is registered to the colour image when
    # loaded: a point's colour is what the colour image shows where the point projects
    seq = next(open_reader("7scenes", shared_data / "7scenes" / "redkitchen",
                           frames=range(100, 101)).sequences())
    frame = seq.frames[0]
    frag = fuse_fragment([frame], with_colors=True)
    image = frame.load_color()
    uv, _ = project(frame.K, frag.points.astype(np.float64))
    errors = []
    for shift in (0, 3):             # 3 px off: the error a misregistration would make
        u, v = np.round(uv).astype(int).T + np.array([[shift], [0]])
        ok = (u >= 0) & (u < image.shape[1]) & (v >= 0) & (v < image.shape[0])
        errors.append(np.abs(image[v[ok], u[ok]].astype(int) - frag.colors[ok]).mean())
    assert errors[0] < 4.0 < errors[1], errors        # measured: 2.7 and 6.6 DN


@pytest.fixture(scope="module")
def wall_root(tmp_path_factory):
    """A hand-made 7-Scenes root: 10 frames sliding along the wall (world = frame 0's camera),
    one camera for colour and depth."""
    root = tmp_path_factory.mktemp("wall")
    scene = root / "wall"
    (scene / "seq-01").mkdir(parents=True)
    for name in ("camera-intrinsics.txt", "color-intrinsics.txt"):
        np.savetxt(scene / name, K_WALL)
    np.savetxt(scene / "depth-to-color.txt", np.eye(4))
    for i in range(10):
        stem = scene / "seq-01" / f"frame-{i:06d}"
        _write_wall_view(stem, 0.02 * i)
        np.savetxt(f"{stem}.pose.txt", make_transform(np.eye(3), [0.02 * i, 0.0, 0.0]))
    return root


def test_colour_survives_prepare_and_pair_dataset(wall_root, tmp_path):
    out = tmp_path / "prepared"
    prepare("7scenes", wall_root, out, progress=False, fragment_frames=5, image_stride=5)
    ds = PairDataset(out)
    assert len(ds) == 4
    s = ds[0]
    assert s.colors is not None and s.colors.dtype == np.uint8
    assert s.colors.shape == s.points.shape
    anchor_x = 0.02 * (s.fragment_frames[0] + 2)
    world = s.points.astype(np.float64) + [anchor_x, 0.0, 0.0]
    inside = _inside_blocks(world)
    assert inside.mean() > 0.5
    assert np.array_equal(s.colors[inside], _wall_texture(world[inside, 0], world[inside, 1]))
    # the in-memory preparation of a raw root gives the same colours
    raw = PairDataset(wall_root, dataset="7scenes", fragment_frames=5, image_stride=5,
                      progress=False)
    assert np.array_equal(raw[0].points, s.points) and np.array_equal(raw[0].colors, s.colors)
    # a fragment prepared before colours were stored stays readable: its pairs have none
    manifest = json.loads((out / "manifest.json").read_text())
    write_cloud(out / manifest["pairs"][0]["cloud"], s.points)
    old = PairDataset(out)[0]
    assert old.colors is None and np.array_equal(old.points, s.points)


def test_map_crops_carry_the_map_colours(wall_root, tmp_path):
    base = PairDataset(wall_root, dataset="7scenes", fragment_frames=5, image_stride=5,
                       progress=False)
    cfg = MixConfig(map_crops=1.0)
    maps = SceneMaps(wall_root, open_reader("7scenes", wall_root).sequences(), cfg, tmp_path)
    s = TrainingMix(base, maps, cfg)[0]
    assert s.name.endswith("+map") and s.colors.shape == s.points.shape
    # the crop is in its prior's camera frame; back in the world (= map) frame its colours are
    # the wall's where its points are (a point of the 2.5 cm map averages 1.5 cm voxels:
    # pixels up to 4 cm away)
    (seq,) = open_reader("7scenes", wall_root).sequences()
    T_world_from_cam = next(f.T_world_from_cam for f in seq.frames if f.index == s.image_index)
    world = transform_points(T_world_from_cam @ s.T_cam_from_cloud, s.points.astype(np.float64))
    inside = _inside_blocks(world, VOXEL + 0.015)
    assert inside.mean() > 0.3
    assert np.array_equal(s.colors[inside], _wall_texture(world[inside, 0], world[inside, 1]))


def test_augmentation_keeps_colours_with_their_points():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (3000, 3), dtype=np.uint8)
    cfg = AugmentConfig(jitter=0.0, max_points=1000)
    out, T, kept = augment_pair(pts, np.eye(4), np.random.default_rng(0), cfg, colors)
    plain, T_plain, none = augment_pair(pts, np.eye(4), np.random.default_rng(0), cfg)
    # colours change no random draw: the same points and pose come out
    assert none is None and np.array_equal(out, plain) and np.array_equal(T, T_plain)
    assert kept.shape == (1000, 3)
    # T = inv(A): undoing the augmentation finds each point's source, whose colour it carries
    back = transform_points(T, out.astype(np.float64))
    dist, src = cKDTree(pts).query(back)
    assert dist.max() < 1e-4
    assert np.array_equal(kept, colors[src])
    # thinning only, without the rigid motion
    out, _, kept = augment_pair(pts, np.eye(4), np.random.default_rng(1),
                                AugmentConfig(enabled=False, max_points=500), colors)
    src = cKDTree(pts).query(out)[1]
    assert len(out) == 500 and np.array_equal(kept, colors[src])


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------

def test_pyramid_averages_colours_into_the_input_voxels():
    cfg = dataclasses.replace(_tiny(*COLOR).point, max_points=10)
    # two points per 5 cm voxel: (x, 0, 0) and (x + 1 cm, 0, 0); 20 voxels -> thinned to 10
    x = np.arange(20) * 0.05 + 0.01
    pts = np.concatenate([np.stack([x, 0 * x, 0 * x], 1),
                          np.stack([x + 0.01, 0 * x, 0 * x], 1)]).astype(np.float32)
    colors = np.concatenate([np.stack([x, x, 0 * x], 1), np.stack([x, 0 * x, 0 * x], 1)])
    pyr = build_point_pyramid(pts, cfg, colors)
    centre = pyr.points[0][:, 0].double().numpy() - 0.005          # the voxel's x of the pair
    assert len(centre) == 10
    np.testing.assert_allclose(pyr.colors.numpy(),
                               np.stack([centre, centre / 2, 0 * centre], 1), atol=1e-6)
    # without use_color the pyramid carries none, and is otherwise the same
    plain = build_point_pyramid(pts, dataclasses.replace(cfg, use_color=False), colors)
    assert plain.colors is None and torch.equal(plain.points[0], pyr.points[0])


def test_default_model_is_unchanged_and_ignores_colours(pair):
    # The shipped checkpoint was written before colour existed, and load_model checks its
    # weights' names and shapes against the build of its config: the default build is the old
    # one. Colour changes only the first KPConv's input width: 1 -> 5 ([1, flag, r, g, b]).
    model, ckpt = load_model(DEFAULT_CHECKPOINT)
    stored = {k: tuple(v.shape) for k, v in ckpt.state_dict.items()}
    first = "point_backbone.encoders.0.0.conv.weight"
    for use_color, width in ((False, 1), (True, 5)):
        cfg = dataclasses.replace(ckpt.config, point=dataclasses.replace(ckpt.config.point,
                                                                         use_color=use_color))
        with torch.device("meta"):
            built = {k: tuple(v.shape) for k, v in A2SI(cfg).state_dict().items()}
        kp, _, out = stored[first]
        assert built == {**stored, first: (kp, width, out)}
    # colours passed to a colourless model change nothing
    cfg = dataclasses.replace(ckpt.config, point=dataclasses.replace(ckpt.config.point,
                                                                     use_color=False))
    with_c = prepare_inputs(pair.image, pair.K, pair.points, cfg, pair.colors)
    without = prepare_inputs(pair.image, pair.K, pair.points, cfg)
    assert with_c.pyramid.colors is None
    if not ckpt.config.point.use_color:
        with torch.no_grad():
            a, b = model.point_backbone(with_c.pyramid), model.point_backbone(without.pyramid)
        assert all(torch.equal(x, y) for x, y in zip(a, b))


def _spy_pyramids(monkeypatch) -> list:
    """The pyramids ``Registrar.register`` builds, in call order."""
    built = []

    def spy(points, point_cfg, colors=None):
        built.append(build_point_pyramid(points, point_cfg, colors))
        return built[-1]

    monkeypatch.setattr(registrar_mod, "build_point_pyramid", spy)
    return built


def test_colour_model_on_coloured_and_colourless_clouds(pair, monkeypatch):
    cfg = _tiny(*COLOR, "point.color_dropout=1.0")
    torch.manual_seed(0)
    net = KPFCNN(cfg.point)
    coloured = prepare_inputs(pair.image, pair.K, pair.points, cfg, pair.colors).pyramid
    colourless = prepare_inputs(pair.image, pair.K, pair.points, cfg).pyramid
    assert coloured.colors.shape == (len(coloured.points[0]), 3) and colourless.colors is None
    feats = net.eval().input_features(coloured)
    assert feats.shape[1] == 5 and torch.all(feats[:, :2] == 1)
    assert torch.equal(feats[:, 2:], coloured.colors)
    assert torch.equal(net.input_features(colourless),
                       torch.tensor([[1.0, 0, 0, 0, 0]]).expand(len(feats), 5))
    with torch.no_grad():
        eval_c, eval_plain = net(coloured), net(colourless)
        assert not torch.allclose(eval_c[1], eval_plain[1])        # the colours are used
        # training mode with dropout 1: every coloured cloud is the colourless one
        train_c = net.train()(coloured)
    assert all(torch.equal(x, y) for x, y in zip(train_c, eval_plain))
    # dropout draws per sample: at 0.5 both inputs occur
    half = KPFCNN(dataclasses.replace(cfg.point, color_dropout=0.5)).train()
    torch.manual_seed(1)
    flags = {float(half.input_features(coloured)[0, 1]) for _ in range(20)}
    assert flags == {0.0, 1.0}
    # the registrar runs on both and hands the colours to the pyramid (uint8 or float alike)
    built = _spy_pyramids(monkeypatch)
    reg = Registrar.from_config(cfg)
    for colors in (pair.colors, pair.colors.astype(np.float64) / 255, None):
        res = reg.register(pair.image, pair.K, pair.points, colors)
        assert res.timings_ms["total"] > 0 and res.T_cam_from_cloud.shape == (4, 4)
    assert torch.allclose(built[0].colors, coloured.colors) and built[2].colors is None
    assert torch.allclose(built[1].colors, coloured.colors, atol=1e-6)


def test_evaluation_passes_colours_unless_told_not_to(pair, monkeypatch):
    cfg = _tiny(*COLOR)
    built = _spy_pyramids(monkeypatch)
    reg = Registrar.from_config(cfg)
    for colors in (True, False):
        res = evaluate_pairs(reg, None, [pair], progress=False, colors=colors)
        assert res["mean"]["num_pairs"] == 1
    assert built[0].colors is not None and built[1].colors is None


@pytest.mark.parametrize("colors, message", [
    ([[0, 0, 0]], "numpy array"),
    (np.zeros((10, 4), np.uint8), "Nx3"),
    (np.zeros((9, 3), np.uint8), "9 rows"),
    (np.zeros((10, 3), np.int32), "dtype int32"),
    (np.full((10, 3), np.nan), "NaN"),
    (np.full((10, 3), 2.0), r"\[0, 1\]"),
])
def test_invalid_colours_are_refused(pair, colors, message):
    cfg = _tiny(*COLOR)
    pts = pair.points[:10]
    with pytest.raises(ValueError, match=message):
        prepare_inputs(pair.image, pair.K, pts, cfg, colors)


def test_removed_points_take_their_colours_with_them(pair, monkeypatch):
    cfg = _tiny(*COLOR)
    pts = pair.points.copy()
    colors = np.full((len(pts), 3), 0.5)
    pts[::7] = np.nan
    colors[::7] = np.nan             # a row whose point is invalid may carry any colour
    pyr = prepare_inputs(pair.image, pair.K, pts, cfg, colors).pyramid
    np.testing.assert_allclose(pyr.colors.numpy(), 0.5, atol=1e-6)
    colors[::7] = 1.0                # were those rows kept, their voxels would show it
    again = prepare_inputs(pair.image, pair.K, pts, cfg, colors).pyramid
    assert torch.equal(again.colors, pyr.colors)
    # the registrar also drops far outliers: a point 200 m away, and its colour
    pts[1] = [200.0, 0.0, 0.0]
    colors[1] = 1.0
    built = _spy_pyramids(monkeypatch)
    res = Registrar.from_config(cfg).register(pair.image, pair.K, pts, colors)
    assert res.num_invalid_points == len(pts[::7]) and res.num_outlier_points == 1
    np.testing.assert_allclose(built[0].colors.numpy(), 0.5, atol=1e-6)


def test_training_smoke_with_colour(tmp_path, monkeypatch):
    pairs = synthetic_pairs(2, colors=True)
    pairs.append(dataclasses.replace(pairs[1], colors=None))       # a colourless cloud too
    flags = []                       # has_color of every training step's input
    real = KPFCNN.input_features

    def spy(self, pyramid):
        feats = real(self, pyramid)
        flags.append((pyramid.colors is not None, float(feats[0, 1])))
        return feats

    monkeypatch.setattr(KPFCNN, "input_features", spy)
    tcfg = TrainConfig(variant="M8", overrides=TINY_OVERRIDES + COLOR + ["point.color_dropout=0.5"],
                       epochs=1, iters_per_epoch=4, lr=1e-3, weight_decay=0.0,
                       keep_epoch_checkpoints=False)
    trainer = Trainer(tcfg, tmp_path / "run", progress=False, train_data=pairs)
    first = trainer.model.point_backbone.encoders[0][0].conv.weight.detach().clone()
    trainer.run()
    records = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if r["kind"] == "train"]
    assert len(losses) == 4 and np.all(np.isfinite(losses))
    # coloured clouds went in with their colours and, dropped, without; colourless ones without
    assert set(flags) == {(True, 1.0), (True, 0.0), (False, 0.0)}, flags
    # the colour channels were trained (no weight decay: only their gradient moves them) ...
    assert not torch.equal(trainer.model.point_backbone.encoders[0][0].conv.weight[:, 2:],
                           first[:, 2:])
    # ... and the checkpoint reloads as a colour model
    _, ckpt = load_model(tmp_path / "run" / "last.pt")
    assert ckpt.config.point.use_color and ckpt.config.point.color_dropout == 0.5
