"""``a2si-bag-eval --save-painted-map`` and ``--map`` (offline): the tiny room's map without
its colours is painted from the images at a trusted start, written as a coloured PLY, and
then localized against as a coloured map; and the errors that name a wrong use."""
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
from _bags import tiny_bag, tiny_map_bag  # noqa: F401 (fixtures)

PAINT = ["--node-arg=-p", "--node-arg=use_cloud_color:=false",
         "--node-arg=-p", "--node-arg=trust_initial_pose:=true"]


@pytest.fixture
def random_weights(monkeypatch):
    # the painting and the flow need no trained network: the trusted start is the first pose
    monkeypatch.setattr(Registrar, "from_checkpoint",
                        lambda *a, **k: Registrar.from_config(make_config("live", "M8")))


def test_the_painted_map_has_the_rooms_colours_and_is_a_map_again(tiny_map_bag, tmp_path,
                                                                   random_weights, monkeypatch):
    painted = tmp_path / "painted.ply"
    assert evaluate.main([str(tiny_map_bag), "--json", str(tmp_path / "a.json"), "--no-progress",
                          "--initial-pose", "--save-painted-map", str(painted), *PAINT]) == 0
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
    monkeypatch.setattr(Localizer, "set_map", lambda self, p, c, f:
                        got.append((p, c)) or original(self, p, c, f))
    summary = evaluate.run_evaluation(tiny_map_bag, tmp_path / "b.json", progress=False,
                                      map_file=painted, initial_pose=True)
    assert len(got[0][0]) == len(points) and np.array_equal(got[0][1], colors)
    assert summary["map_file"] == str(painted) and summary["frames"] == 5


def test_nothing_painted_writes_nothing_and_says_why(tiny_map_bag, tmp_path, random_weights):
    painted = tmp_path / "painted.ply"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # colours used: nothing to paint
        assert evaluate.main([str(tiny_map_bag), "--json", str(tmp_path / "a.json"),
                              "--no-progress", "--initial-pose",
                              "--save-painted-map", str(painted)]) == 0
    assert not painted.exists()
    assert any("nothing was painted" in str(w.message) for w in caught)


def test_wrong_uses_are_named(tiny_bag, tiny_map_bag, tmp_path, capsys):
    out = str(tmp_path / "x.json")
    write_map_file(tmp_path / "m.ply", np.zeros((10, 3)))
    for argv in ([str(tiny_map_bag), "--live", "--map", str(tmp_path / "m.ply")],
                 [str(tiny_map_bag), "--live", "--save-painted-map", str(tmp_path / "p.ply")],
                 [str(tiny_bag), "--map", str(tmp_path / "m.ply")],
                 [str(tiny_map_bag), "--map", str(tmp_path / "missing.ply")]):
        assert evaluate.main([*argv, "--json", out, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "offline only" in err and "has no map" in err and "does not exist" in err
