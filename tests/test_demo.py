"""a2si-demo's input bags: the default (fragments) and ``--map`` (map mode on the far-view
frames), built from a tiny 7-Scenes-layout scene in place of ../shared/data."""
from __future__ import annotations

import pytest

import bags.demo as demo
from bags.replay import inspect_bag
from _bags import write_tiny_7scenes


@pytest.fixture()
def shared(tmp_path, monkeypatch):
    root = tmp_path / "data"
    write_tiny_7scenes(root / "7scenes", scene="redkitchen")
    monkeypatch.setattr(demo, "SHARED_DATA", root)
    return root


def test_map_demo_bag_holds_the_map_and_the_images(shared, tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "MAP_FRAMES", "0:10")
    monkeypatch.setattr(demo, "MAP_STRIDE", 5)
    bag, what = demo.build_input(tmp_path / "work", map_mode=True)
    info = inspect_bag(bag)
    assert "/map/cloud" in info.topics and "/cloud/fragment" not in info.topics
    assert info.counts["/camera/image_raw"] == 2 and info.counts["/map/cloud"] == 1
    assert "map mode" in what


def test_map_demo_without_the_real_frames_says_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "SHARED_DATA", tmp_path / "absent")
    with pytest.raises(ValueError, match="redkitchen"):
        demo.build_input(tmp_path / "work", map_mode=True)


def test_the_colorless_demo_asks_the_node_to_ignore_the_colours_and_trust_the_start(tmp_path):
    args = demo.node_arguments(True, False, True, tmp_path)
    assert args == ["-p", "mode:=map", "-p", "use_cloud_color:=false",
                    "-p", "trust_initial_pose:=true",
                    "-p", f"painted_map_file:={tmp_path / 'painted_map.ply'}"]
    assert demo.node_arguments(False, False, False, tmp_path) is None
    assert f"view_index_cache:={tmp_path / 'view_index'}" in demo.node_arguments(
        True, True, False, tmp_path)


@pytest.mark.parametrize("argv, message", [(["--colorless", "--search"], "needs the map's colours"),
                                           (["--colorless", "--fragment"], "map mode's")])
def test_demo_options_that_cannot_go_together_are_refused(shared, argv, message, capsys):
    with pytest.raises(SystemExit):
        demo.main(argv)
    assert message in capsys.readouterr().err
