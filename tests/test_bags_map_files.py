"""The node's map files in ``a2si-bag-eval`` (offline, as the node honours them):
``painted_map_file``, the tiny room's map without its colours painted from the images at a
trusted start and written as a coloured PLY; ``map_file``, that PLY localized against as a
coloured map; ``map_paint_file``, the same paint put back on the map without colours; and
the errors that name a wrong use."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from a2si_core.config import make_config
from a2si_core.localizer import Localizer
from a2si_core.map_file import read_map_file, write_map_file
from a2si_core.registrar import Registrar
from bags import evaluate
from bags.replay import read_frames
from _bags import ros_env, tiny_bag, tiny_map_bag  # noqa: F401 (fixtures)

PAINT = ["--node-arg=-p", "--node-arg=use_cloud_color:=false",
         "--node-arg=-p", "--node-arg=trust_initial_pose:=true"]


def _param(name: str, value) -> list[str]:
    return ["--node-arg=-p", f"--node-arg={name}:={value}"]


@pytest.fixture
def random_weights(monkeypatch):
    # the painting and the flow need no trained network: the trusted start is the first pose
    monkeypatch.setattr(Registrar, "from_checkpoint",
                        lambda *a, **k: Registrar.from_config(make_config("live", "M8")))


def test_the_painted_map_has_the_rooms_colours_and_is_a_map_again(tiny_map_bag, tmp_path,
                                                                   random_weights, monkeypatch):
    painted = tmp_path / "painted.ply"
    assert evaluate.main([str(tiny_map_bag), "--json", str(tmp_path / "a.json"), "--no-progress",
                          "--initial-pose", *_param("painted_map_file", painted), *PAINT]) == 0
    points, colors = read_map_file(painted)
    first = next(read_frames(tiny_map_bag))
    assert colors is not None and 1000 < len(points) <= len(first.points)
    # each painted point is a map point, and its colour is near the one its RGB-D frames
    # gave it (the bag's map colours, which the run did not see)
    distance, nearest = cKDTree(first.points).query(points)
    assert distance.max() < 1e-5
    error = np.abs(colors.astype(int) - first.colors[nearest].astype(int)).mean(axis=1)
    assert np.median(error) < 20, np.median(error)
    # the painted map as the map of another run: the localizer gets its points and colours
    got = []
    original = Localizer.set_map
    monkeypatch.setattr(Localizer, "set_map", lambda self, p, c, f, paint=None:
                        got.append((p, c)) or original(self, p, c, f, paint))
    summary = evaluate.run_evaluation(tiny_map_bag, tmp_path / "b.json", progress=False,
                                      node_args=["-p", f"map_file:={painted}"],
                                      initial_pose=True)
    assert len(got[0][0]) == len(points) and np.array_equal(got[0][1], colors)
    assert summary["map_file"] == str(painted) and summary["frames"] == 5
    # the paint put back on the bag's map without colours: its painted points, as painted
    loc = []
    monkeypatch.setattr(Localizer, "set_map", lambda self, p, c, f, paint=None:
                        loc.append(self) or original(self, p, c, f, paint))
    evaluate.run_evaluation(tiny_map_bag, tmp_path / "c.json", progress=False,
                            node_args=["-p", f"map_paint_file:={painted}",
                                       "-p", "use_cloud_color:=false"])
    search_points, search_colors, _ = loc[0].search_map
    assert loc[0].map_colors is None
    assert len(points) <= len(search_points) <= 1.05 * len(points)
    # each painted point has its colour again
    distance, nearest = cKDTree(search_points).query(points)
    assert distance.max() < 1e-6 and np.array_equal(search_colors[nearest], colors)


def test_nothing_painted_writes_nothing_and_says_why(tiny_map_bag, tmp_path, random_weights):
    painted = tmp_path / "painted.ply"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # colours used: nothing to paint
        assert evaluate.main([str(tiny_map_bag), "--json", str(tmp_path / "a.json"),
                              "--no-progress", "--initial-pose",
                              *_param("painted_map_file", painted)]) == 0
    assert not painted.exists()
    assert any("nothing was painted" in str(w.message) for w in caught)


def test_wrong_uses_are_named(tiny_bag, tiny_map_bag, tmp_path, capsys):
    out = str(tmp_path / "x.json")
    write_map_file(tmp_path / "m.ply", np.zeros((10, 3)))
    for argv in ([str(tiny_bag), *_param("map_file", tmp_path / "m.ply")],
                 [str(tiny_map_bag), *_param("map_file", tmp_path / "missing.ply")],
                 [str(tiny_map_bag), *_param("map_paint_file", tmp_path / "m.ply")]):
        assert evaluate.main([*argv, "--json", out, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "has no map: map_file" in err and "map_file: map file" in err
    assert "does not exist" in err and "has no colours" in err


def test_live_the_node_reads_its_map_file_and_writes_what_it_painted(ros_env, tiny_map_bag,
                                                                     tmp_path):
    """Live: the node given map_file (the bag's map without colours, as a lidar's file)
    does not wait for the bag's map, and writes the painted map when it stops."""
    first = next(read_frames(tiny_map_bag))
    lidar = write_map_file(tmp_path / "lidar.ply", first.points)
    painted = tmp_path / "painted.ply"
    records, extras = evaluate.evaluate_live(
        tiny_map_bag, rate=0.5, out_dir=tmp_path / "live", progress=False, initial_pose=True,
        node_args=["-p", f"map_file:={lidar}", "-p", f"painted_map_file:={painted}",
                   "-p", "trust_initial_pose:=true", "-p", "painted_map_period:=60.0"])
    log = extras["node_log"]
    assert extras["node_exit_code"] == 0, log
    assert len(records) == 5 and sum(r.status == "registered" for r in records) >= 1
    points, colors = read_map_file(painted)          # written at the stop: the period is 60 s
    assert colors is not None and len(points) > 1000
