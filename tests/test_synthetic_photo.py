"""a2si-synth's photo textures and Kinect v1 depth model (tiny images, few small renders)."""
import hashlib
import json

import cv2
import numpy as np
import pytest

from a2si_core.data import synthetic
from a2si_core.data.readers import SEVEN_SCENES_K
from a2si_core.data.synthetic import room as room_mod
from a2si_core.data.synthetic import sensor
from a2si_core.data.synthetic.textures import Material

SMALL_W, SMALL_H = 96, 72                    # renders at 3/20 of 640x480


def _small_K():
    K = SEVEN_SCENES_K.copy()
    K[:2] *= SMALL_W / 640
    return K


def _write_photo(path, rgb):
    assert cv2.imwrite(str(path), cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    return path


def _noise_photos(folder, count=3, seed=0):
    rng = np.random.default_rng(seed)
    folder.mkdir(exist_ok=True)
    return [_write_photo(folder / f"p{k}.png", rng.integers(0, 256, (24, 32, 3)))
            for k in range(count)]


def _chromaticity(rgb):
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / rgb.sum(-1, keepdims=True)


def test_default_render_is_unchanged(tmp_path):
    """Frame 0 of `a2si-synth --layout 7scenes --seed 3` as rendered before photo textures and
    the kinect model existed (decoded pixels, so a PNG encoder change does not matter). If
    this fails, the default render changed: the documented training data would differ."""
    assert synthetic.main(["--layout", "7scenes", "--seed", "3", "--frames", "1", "--scene", "t",
                           "--out", str(tmp_path), "--quiet"]) == 0
    seq = tmp_path / "t" / "seq-01"
    digest = {k: hashlib.sha256(cv2.imread(str(seq / f"frame-000000.{k}.png"), -1).tobytes())
              .hexdigest() for k in ("color", "depth")}
    assert digest == {
        "color": "79c9c94ed55d6ec61c1a54a87551d1ee1d7021dacb41a5f4e03394e4fc40448f",
        "depth": "7a986aa215d450c25f3e62aab8e88b67edbb3160fe2a1f8cb9950e5dd4b36a66"}
    marker = json.loads((seq / synthetic.COMPLETE_MARKER).read_text())
    assert not any(k.startswith(("photo", "depth_noise")) for k in marker)


def test_constant_photo_gives_its_colour_through_the_cli(tmp_path):
    colour = np.array([120, 40, 70])
    _write_photo(tmp_path / "flat.png", np.broadcast_to(colour, (16, 20, 3)))
    out = tmp_path / "out"
    assert synthetic.main(["--layout", "7scenes", "--seed", "3", "--frames", "1", "--out", str(out),
                           "--photo-textures", str(tmp_path), "--photo-share", "1",
                           "--photo-jitter", "0", "--no-noise", "--quiet"]) == 0
    seq = out / "synth" / "seq-01"
    rgb = cv2.cvtColor(cv2.imread(str(seq / "frame-000000.color.png")), cv2.COLOR_BGR2RGB)
    hit = cv2.imread(str(seq / "frame-000000.depth.png"), -1) > 0
    assert hit.mean() > 0.9
    # every surface is that colour under the Lambertian shading (uint8 rounding aside)
    err = np.abs(_chromaticity(rgb[hit]) - _chromaticity(colour)).max(-1)
    assert np.percentile(err, 99) < 0.03
    marker = json.loads((seq / synthetic.COMPLETE_MARKER).read_text())
    assert marker["photo_share"] == 1.0 and marker["photo_count"] == 1


def test_surfaces_show_only_the_given_photos(tmp_path):
    red = _write_photo(tmp_path / "red.png", np.broadcast_to([200, 30, 20], (12, 12, 3)))
    blue = _write_photo(tmp_path / "blue.jpg", np.broadcast_to([20, 40, 200], (12, 12, 3)))
    room = synthetic.make_room(3, [red, blue], photo_share=1.0, photo_jitter=0.0)
    assert all(isinstance(o.material, synthetic.PhotoMaterial) for o in room.objects)
    assert {o.material.source for o in room.objects} == {"red.png", "blue.jpg"}
    pose = synthetic.handheld_trajectory(3, 1, 1, room)[0]
    color, depth, _ = room.render(pose, _small_K(), SMALL_W, SMALL_H)
    chroma = _chromaticity(color[depth > 0])
    d_red = np.abs(chroma - _chromaticity([200, 30, 20])).max(-1)
    d_blue = np.abs(chroma - _chromaticity([20, 40, 200])).max(-1)
    assert np.all(np.minimum(d_red, d_blue) < 0.05)   # jpeg: blue is a little off its value
    assert (d_red < 0.05).any() and (d_blue < 0.05).any()


def test_photo_texture_pixels_come_from_the_crop():
    tex = np.random.default_rng(1).random((8, 8, 3)).astype(np.float32)
    mat = synthetic.PhotoMaterial(tex, tile=0.8, offsets=np.zeros((6, 2)), source="x")
    # texel centres of a +z face (u = x, v = y): exactly the texture's pixels
    r, c = np.mgrid[0:8, 0:8]
    pts = np.stack([(c.ravel() + 0.5) / 8 * 0.8, (r.ravel() + 0.5) / 8 * 0.8, np.zeros(64)], 1)
    normals = np.tile([0.0, 0.0, 1.0], (64, 1))
    np.testing.assert_allclose(mat.color(pts, normals), tex.reshape(-1, 3), atol=1e-6)
    # mirror repeats: one tile further along x shows the crop mirrored
    mirrored = mat.color(pts + [0.8, 0.0, 0.0], normals)
    np.testing.assert_allclose(mirrored, tex[:, ::-1].reshape(-1, 3), atol=1e-6)
    with pytest.raises(ValueError, match="normal"):
        mat.color(pts)


def test_photo_room_repeats_by_seed_and_keeps_the_geometry(tmp_path):
    photos = _noise_photos(tmp_path)
    a = synthetic.make_room(5, photos, photo_share=0.6)
    b = synthetic.make_room(5, photos, photo_share=0.6)
    c = synthetic.make_room(6, photos, photo_share=0.6)
    plain = synthetic.make_room(5)
    kinds = [isinstance(o.material, synthetic.PhotoMaterial) for o in a.objects]
    assert 0.3 < np.mean(kinds) < 0.9
    for oa, ob, op in zip(a.objects, b.objects, plain.objects, strict=True):
        assert type(oa.material) is type(ob.material)
        if isinstance(oa.material, synthetic.PhotoMaterial):
            assert np.array_equal(oa.material.texture, ob.material.texture)
            assert oa.material.tile == ob.material.tile
        else:                                  # the procedural material it kept
            assert np.array_equal(oa.material.palette, op.material.palette)
        # the geometry is the procedural room's
        assert np.array_equal(oa.T_room_from_obj, op.T_room_from_obj)
        assert np.array_equal(np.asarray(oa.mesh.vertices), np.asarray(op.mesh.vertices))
    tex_a = [o.material.texture for o in a.objects if isinstance(o.material, synthetic.PhotoMaterial)]
    tex_c = [o.material.texture for o in c.objects if isinstance(o.material, synthetic.PhotoMaterial)]
    assert not np.array_equal(tex_a[0], tex_c[0])
    none = synthetic.make_room(5, photos, photo_share=0.0)
    assert all(isinstance(o.material, Material) for o in none.objects)
    with pytest.raises(ValueError, match="share"):
        synthetic.make_room(5, photos, photo_share=1.5)


def _fake_seven_scenes(root, frames=5):
    seq = root / "kitchen" / "seq-01"
    seq.mkdir(parents=True)
    for i in range(frames):
        _write_photo(seq / f"frame-{i:06d}.color.png", np.full((8, 8, 3), 10 * i))
        cv2.imwrite(str(seq / f"frame-{i:06d}.depth.png"), np.full((8, 8), 1000, np.uint16))
        np.savetxt(seq / f"frame-{i:06d}.pose.txt", np.eye(4))
    return root / "kitchen"


def test_photo_paths_of_a_folder_and_of_seven_scenes_frames(tmp_path):
    photos = _noise_photos(tmp_path / "imgs", count=2)
    cv2.imwrite(str(tmp_path / "imgs" / "x.depth.png"), np.zeros((8, 8), np.uint16))
    (tmp_path / "imgs" / "notes.txt").write_text("not an image")
    assert synthetic.photo_paths(tmp_path / "imgs") == photos
    scene = _fake_seven_scenes(tmp_path / "7s")
    picked = synthetic.photo_paths(scene, "0:2,3:5")
    assert [p.name for p in picked] == [f"frame-{i:06d}.color.png" for i in (0, 1, 3, 4)]
    with pytest.warns(UserWarning, match="validation"):    # a folder of scenes too, all frames
        assert len(synthetic.photo_paths(tmp_path / "7s")) == 5
    with pytest.raises(ValueError, match="7-Scenes"):
        synthetic.photo_paths(tmp_path / "imgs", "0:2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no photographs"):
        synthetic.photo_paths(tmp_path / "empty")
    with pytest.raises(ValueError, match="not a folder"):
        synthetic.photo_paths(tmp_path / "missing")


def test_photo_paths_keep_redkitchen_validation_frames_out(shared_data):
    paths = synthetic.photo_paths(shared_data / "7scenes" / "redkitchen", "0:275,475:600")
    index = [int(p.name[len("frame-"):len("frame-") + 6]) for p in paths]
    assert index == list(range(275)) + list(range(475, 600))


def test_cli_refuses_contradicting_options(tmp_path, capsys):
    base = ["--layout", "7scenes", "--frames", "1", "--out", str(tmp_path / "o"), "--quiet"]
    for extra in (["--photo-share", "0.5"], ["--photo-frames", "0:10"],
                  ["--no-noise", "--depth-noise", "kinect"]):
        with pytest.raises(SystemExit) as exc:
            synthetic.main(base + extra)
        assert exc.value.code == 2
    assert synthetic.main(base + ["--photo-textures", str(tmp_path / "missing")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- Kinect v1 depth model

FX = 585.0


def _wall_error_std(z, rng, shape=(240, 320)):
    depth = np.full(shape, z)
    out = sensor.structured_light_depth(depth, np.ones(shape), rng, FX)
    valid = out > 0
    assert valid.mean() > 0.99
    return float(np.std(out[valid] - z)), out[valid]


def test_kinect_axial_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    fb = FX * sensor.KINECT_V1_BASELINE
    stds = {}
    for z in (1.0, 3.0):
        std, values = _wall_error_std(z, rng)
        # Gaussian axial noise plus the rounding of disparity to 1/8 px steps
        step = z * z / fb * sensor.KINECT_V1_DISPARITY_STEP
        expected = np.hypot(synthetic.kinect_axial_sigma(z), step / np.sqrt(12))
        assert std == pytest.approx(expected, rel=0.15), z
        # every depth is the inverse of a disparity on the 1/8 px grid
        d8 = fb / values / sensor.KINECT_V1_DISPARITY_STEP
        np.testing.assert_allclose(d8, np.round(d8), atol=1e-6)
        stds[z] = std
    # sigma(3) / sigma(1) = (0.0012 + 0.0019 * 6.76) / (0.0012 + 0.0019 * 0.36) = 7.3
    assert 5.5 < stds[3.0] / stds[1.0] < 10


def test_kinect_depth_missing_at_grazing_angles_and_out_of_range():
    rng = np.random.default_rng(1)
    depth = np.full((120, 160), 1.5)

    def valid_share(cos_deg=0.0, z=None):
        d = depth if z is None else np.full_like(depth, z)
        cos = np.full_like(depth, np.cos(np.deg2rad(cos_deg)))
        return (sensor.structured_light_depth(d, cos, rng, FX) > 0).mean()

    assert valid_share(60) > 0.98
    assert 0.2 < valid_share(75) < 0.8           # the dropout ramp, 70 -> 80 deg
    assert valid_share(82) == 0.0
    assert valid_share(z=4.2) == 0.0 and valid_share(z=0.4) == 0.0
    assert valid_share(z=3.9) > 0.98


def test_kinect_edges_are_ragged_and_lose_depth():
    rng = np.random.default_rng(2)
    depth = np.full((200, 200), 2.0)
    depth[:, :100] = 1.0                          # a foreground edge at column 100
    out = sensor.structured_light_depth(depth, np.ones_like(depth), rng, FX)
    near_edge = out[:, 98:102]
    assert (near_edge == 0).mean() > 0.2          # depth missing beside the jump
    assert (out[:, 10:90] == 0).mean() < 0.01 and (out[:, 110:190] == 0).mean() < 0.01
    # lateral jitter: some pixels left of the edge read the far side and vice versa
    assert (np.abs(out[:, 99] - 2.0) < 0.1).any() and (np.abs(out[:, 100] - 1.0) < 0.1).any()


def _box_object(size, center):
    mesh, T = room_mod._box(size, center)
    return synthetic.SceneObject(mesh, T, Material("plain", np.full((3, 3), 0.5), 0.3, 1))


def test_projector_shadow_falls_beside_the_foreground_edge_away_from_the_projector():
    # camera frame = room frame: a wall 3 m ahead and a box in front of it at 1.5 m
    room = synthetic.Room(np.array([4.0, 4.0, 4.0]),
                          [_box_object([4, 4, 0.1], [0, 0, 3.05]),
                           _box_object([0.4, 0.4, 0.4], [0, 0, 1.5])])
    K = _small_K()
    _, depth, _ = room.render(np.eye(4), K, SMALL_W, SMALL_H)
    shadow = room.projector_shadow(np.eye(4), K, depth, sensor.KINECT_V1_BASELINE)
    box_cols = np.nonzero((depth > 0) & (depth < 2))[1]
    shadow_rows, shadow_cols = np.nonzero(shadow)
    # width f b (1/z_front - 1/z_wall) = 87.75 px * 0.075 m * (1/1.3 - 1/3) / m ~ 2.9 px
    assert 1 <= len(np.unique(shadow_cols)) <= 5
    assert np.all(np.abs(depth[shadow] - 3.0) < 1e-3)            # on the wall only
    # the projector is to the camera's right (+x): the shadow is on the box's left
    assert shadow_cols.max() < box_cols.min() and shadow_cols.min() >= box_cols.min() - 6
    assert not shadow[:, box_cols.max() + 1:].any()


def test_kinect_render_through_the_cli(tmp_path):
    out = {}
    for name, extra in (("simple", []), ("kinect", ["--depth-noise", "kinect"])):
        assert synthetic.main(["--layout", "7scenes", "--seed", "3", "--frames", "1",
                               "--out", str(tmp_path / name), "--quiet"] + extra) == 0
        seq = tmp_path / name / "synth" / "seq-01"
        out[name] = cv2.imread(str(seq / "frame-000000.depth.png"), -1)
        marker = json.loads((seq / synthetic.COMPLETE_MARKER).read_text())
        assert marker.get("depth_noise") == (None if name == "simple" else "kinect")
    # the same frame: more missing (shadows, edges, grazing), same surfaces where both see
    assert (out["kinect"] == 0).mean() > (out["simple"] == 0).mean() + 0.01
    both = (out["kinect"] > 0) & (out["simple"] > 0)
    assert np.median(np.abs(out["kinect"][both].astype(float) - out["simple"][both])) < 20
    assert out["kinect"].max() <= 4100              # nothing past 4 m (+ noise)
