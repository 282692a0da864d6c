"""View distance of evaluation images from the training cameras, RR per distance / gap bucket."""
import json
import math

import numpy as np
import pytest
import torch

from _train import TINY_OVERRIDES
from a2si_core.checkpoint import save_checkpoint
from a2si_core.config import apply_overrides, make_config
from a2si_core.data.synthetic import make_scene
from a2si_core.geometry import make_transform
from a2si_core.model.a2si import A2SI
from a2si_core.train.evaluate import main as eval_main
from a2si_core.view_distance import (NO_TRAINING_VIEW, Cameras, bucket_report, distance_buckets,
                                     distance_labels, format_report, fragment_gap, gap_buckets,
                                     gap_labels, read_cameras, view_distance)


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0],
                     [-math.sin(a), 0.0, math.cos(a)]])


def camera(x: float, y: float = 0.0, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """T_world_from_cam at (x, y, z), its optical axis turned by yaw_deg about world y."""
    return make_transform(rot_y(yaw_deg), [x, y, z])


# Training cameras on a line along x, 0.1 m apart, all looking along +z.
LINE = np.stack([camera(0.1 * i) for i in range(6)])


def test_view_distance_is_the_nearest_camera_on_the_line():
    assert view_distance(camera(0.23), LINE) == pytest.approx(0.03)
    assert view_distance(camera(0.8), LINE) == pytest.approx(0.3)          # past the end
    assert view_distance(camera(0.2, y=0.4), LINE) == pytest.approx(0.4)   # off the line
    assert view_distance(LINE[3], LINE) == 0.0                             # a training view


def test_cameras_looking_elsewhere_are_not_training_views():
    assert view_distance(camera(0.2, yaw_deg=30.0), LINE) == math.inf
    assert view_distance(camera(0.2, yaw_deg=-30.0), LINE) == math.inf
    assert view_distance(camera(0.2, yaw_deg=10.0), LINE) == pytest.approx(0.0)
    assert view_distance(camera(0.2, yaw_deg=20.0), LINE) == pytest.approx(0.0)  # limit: in
    # a rotation about the optical axis keeps the viewing direction
    rolled = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                            [0.4, 0.0, 0.0])
    assert view_distance(rolled, LINE) == pytest.approx(0.0)
    # the angle is a parameter; a nearer camera looking 30 deg away wins once it is allowed
    mixed = np.stack([camera(0.0, yaw_deg=30.0), camera(1.0)])
    assert view_distance(camera(0.1), mixed) == pytest.approx(0.9)
    assert view_distance(camera(0.1), mixed, max_angle_deg=35.0) == pytest.approx(0.1)
    assert view_distance(camera(0.1), np.zeros((0, 4, 4))) == math.inf


def test_other_scene_has_no_training_view_other_sequences_of_the_scene_count():
    train = Cameras({("kitchen", "seq-01"): np.arange(6), ("kitchen", "seq-02"): np.arange(1),
                     ("hall", "seq-01"): np.arange(1)},
                    {("kitchen", "seq-01"): LINE, ("kitchen", "seq-02"): camera(2.0)[None],
                     ("hall", "seq-01"): camera(0.23)[None]})
    assert train.view_distance("kitchen", camera(0.23)) == pytest.approx(0.03)
    assert train.view_distance("kitchen", camera(1.9)) == pytest.approx(0.1)   # seq-02's camera
    assert train.view_distance("stairs", camera(0.23)) == math.inf
    assert np.array_equal(train.pose("kitchen", "seq-01", 4), LINE[4])
    with pytest.raises(KeyError, match="frame 9 of kitchen/seq-01"):
        train.pose("kitchen", "seq-01", 9)


def test_cameras_union_keeps_each_frame_once():
    key = ("kitchen", "seq-01")
    a = Cameras({key: np.array([0, 1, 2])}, {key: LINE[:3]})
    b = Cameras({key: np.array([2, 3]), ("hall", "seq-01"): np.array([7])},
                {key: LINE[2:4], ("hall", "seq-01"): LINE[:1]})
    u = a.union(b)
    assert len(u) == 5
    assert u.indices[key].tolist() == [0, 1, 2, 3]
    assert np.array_equal(u.pose("kitchen", "seq-01", 3), LINE[3])
    assert np.array_equal(u.pose("hall", "seq-01", 7), LINE[0])


def test_distance_buckets_hold_their_lower_edge():
    assert distance_labels() == ["<0.2", "0.2-0.4", "0.4-0.6", ">=0.6", NO_TRAINING_VIEW]
    d = [0.0, 0.1999, 0.2, 0.3999, 0.4, 0.5999, 0.6, 7.0, math.inf]
    assert distance_buckets(d).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4]
    assert distance_labels((0.5,)) == ["<0.5", ">=0.5", NO_TRAINING_VIEW]
    assert distance_buckets([0.49, 0.5, math.inf], (0.5,)).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match=">= 0 or inf"):
        distance_buckets([math.nan])
    with pytest.raises(ValueError, match="increasing"):
        distance_buckets([0.1], (0.4, 0.2))


def test_gap_buckets_hold_their_upper_edge():
    assert gap_labels() == ["<=25", "26-75", "76-150", ">150"]
    g = [0, 25, 25.5, 26, 75, 76, 150, 151, 600]
    assert gap_buckets(g).tolist() == [0, 0, 1, 1, 1, 2, 2, 3, 3]
    assert fragment_gap(0, (0, 24)) == 12.0          # the paper's fragments: centre = anchor
    assert fragment_gap(300, (350, 374)) == 62.0
    assert fragment_gap(10, (0, 5)) == 7.5           # even length: between two frames
    with pytest.raises(ValueError, match="whole frames"):
        gap_buckets([3], (2.5,))


def test_bucket_report_on_hand_records():
    #          pair:   0     1     2     3     4        5       6
    success = [True, False, True, True, False, False, True]
    ir = [0.5, 0.1, math.nan, 0.3, 0.0, 0.2, 0.4]
    dist = [0.05, 0.05, 0.3, 0.3, 0.7, math.inf, 0.45]
    gap = [0, 12, 30, 80, 200, 200, 25]
    views = ["a", "a", "b", "c", "d", "e", "f"]      # pairs 0 and 1 share image a
    rep = bucket_report(success, ir, gap=gap, distances=dist, views=views)
    rows = {r["bucket"]: r for r in rep["distance"]}
    assert [r["bucket"] for r in rep["distance"]] == distance_labels()
    assert rows["<0.2"]["pairs"] == 2 and rows["<0.2"]["RR"] == 0.5
    assert rows["<0.2"]["IR"] == pytest.approx(0.3)
    assert rows["0.2-0.4"]["RR"] == 1.0 and rows["0.2-0.4"]["IR"] == pytest.approx(0.3)  # NaN out
    assert rows["0.4-0.6"]["pairs"] == 1 and rows["0.4-0.6"]["RR"] == 1.0
    assert rows[">=0.6"]["RR"] == 0.0 and rows[NO_TRAINING_VIEW]["pairs"] == 1
    gaps = {r["bucket"]: r for r in rep["gap"]}
    assert [gaps[k]["pairs"] for k in gap_labels()] == [3, 1, 1, 2]
    assert gaps["<=25"]["RR"] == pytest.approx(2 / 3) and gaps[">150"]["RR"] == 0.0
    assert gaps["26-75"]["IR"] != gaps["26-75"]["IR"]                   # only a NaN IR: NaN
    hist = rep["histogram"]
    assert hist["buckets"] == distance_labels()
    assert hist["views"] == [1, 2, 1, 1, 1]           # image a counted once
    assert hist["median_m"] == pytest.approx(0.3)     # of 0.05, 0.3, 0.3, 0.7, 0.45
    text = format_report(rep)
    assert "6 images, median 0.30 m" in text and "no training view" in text and "26-75" in text
    # without the training cameras there is only the gap table
    assert set(bucket_report(success, ir, gap=gap)) == {"gap"}
    empty = bucket_report([True], [0.5], distances=[0.1])["distance"]
    assert empty[1]["pairs"] == 0 and math.isnan(empty[1]["RR"]) and math.isnan(empty[1]["IR"])
    with pytest.raises(ValueError, match="view distances"):
        bucket_report(success, ir, distances=dist[:3])


def test_real_far_view_split(shared_data):
    """The issue's far-view split: 43 % of the views of 300-449 lie > 0.4 m from a training
    view of 0:275,475:600 looking within 20 deg (measured there independently)."""
    root = shared_data / "7scenes" / "redkitchen"
    train = read_cameras("7scenes", root, [range(0, 275), range(475, 600)])
    key = ("redkitchen", "seq-01")
    assert list(train.indices) == [key] and len(train) == 400
    assert 300 not in train.indices[key] and 474 not in train.indices[key]
    evaluated = read_cameras("7scenes", root, [range(300, 450)])
    d = np.array([train.view_distance("redkitchen", evaluated.pose(*key, i))
                  for i in range(300, 450)])
    assert np.isfinite(d).all()
    assert 0.40 <= (d > 0.4).mean() <= 0.46
    assert train.view_distance("redkitchen", train.pose(*key, 100)) == 0.0
    stairs = read_cameras("7scenes", shared_data / "7scenes" / "stairs")
    assert sorted(stairs.indices) == [("stairs", f"seq-0{k}") for k in range(1, 5)]
    assert all(v.tolist() == [0, 1, 2] for v in stairs.indices.values())
    assert train.view_distance("stairs", stairs.pose("stairs", "seq-01", 0)) == math.inf
    with pytest.raises(ValueError, match="no 7scenes frames"):
        read_cameras("7scenes", root, [range(700, 800)])


def test_eval_cli_reports_view_distance_and_gaps(tmp_path, capsys):
    torch.set_num_threads(1)
    root = tmp_path / "synth"
    make_scene(root, layout="7scenes", seed=3, frames=12, noise=False)
    cfg = apply_overrides(make_config("live", "M8"), TINY_OVERRIDES)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", A2SI(cfg), cfg)
    out_json = tmp_path / "eval.json"
    common = ["--dataset", "synthetic", "--root", str(root), "--fragment-frames", "6",
              "--image-stride", "6", "--checkpoint", str(ckpt), "--json", str(out_json),
              "--cache-dir", str(tmp_path / "cache"), "--quiet"]
    assert eval_main(common + ["--train-frames", "0:6"]) == 2
    assert "--train-frames needs --train-data" in capsys.readouterr().err
    rc = eval_main(common + ["--train-data", f"synthetic:{root}", "--train-frames", "0:6",
                             "--out-dir", str(tmp_path / "pics"), "--pictures", "0"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "View distance: nearest training camera looking within 20 deg" in printed
    assert "Image-fragment gap" in printed
    res = json.loads(out_json.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    gen, pairs = res["generalisation"], res["pairs"]
    assert gen["train_data"] == [f"synthetic:{root}"] and gen["train_cameras"] == 6
    images = {p["image_index"] for p in pairs}
    assert 0 in images and sum(gen["histogram"]["views"]) == len(images)
    for p in pairs:
        start, end = p["fragment"]
        assert p["gap"] == abs(p["image_index"] - (start + end) / 2)
        if p["image_index"] < 6:                    # a training frame itself
            assert p["view_distance"] == 0.0
    assert sum(r["pairs"] for r in gen["distance"]) == len(pairs)
    assert sum(r["pairs"] for r in gen["gap"]) == len(pairs)
    assert (tmp_path / "pics" / "generalisation.png").stat().st_size > 1000
