"""a2si-eval on a tiny synthetic raw folder: the Table 1 print-out, the JSON, the pictures."""
import json
import math

import pytest
import torch

from _train import TINY_OVERRIDES
from a2si_core.checkpoint import save_checkpoint
from a2si_core.config import apply_overrides, make_config
from a2si_core.data.synthetic import make_scene
from a2si_core.model.a2si import A2SI
from a2si_core.train.evaluate import main as eval_main


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    make_scene(root, layout="7scenes", seed=3, frames=12, noise=False)
    return root


def test_eval_prints_table_and_writes_json(synth_root, tmp_path, capsys):
    torch.set_num_threads(1)
    cfg = apply_overrides(make_config("live", "M8"), TINY_OVERRIDES)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", A2SI(cfg), cfg)
    out_json = tmp_path / "res" / "eval.json"
    rc = eval_main(["--dataset", "synthetic", "--root", str(synth_root), "--fragment-frames", "6",
                    "--image-stride", "6", "--checkpoint", str(ckpt), "--variant", "M8",
                    "--json", str(out_json), "--out-dir", str(tmp_path / "pics"),
                    "--pictures", "1", "--cache-dir", str(tmp_path / "cache"), "--quiet"])
    printed = capsys.readouterr().out
    assert rc == 0
    for title in ("Inlier Ratio (%)", "Feature Matching Recall (%)", "Registration Recall (%)",
                  "PIR(%)", "RRE(deg)", "RTE(m)", "Mean", "synth"):
        assert title in printed, title
    res = json.loads(out_json.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert set(res["mean"]) >= {"IR", "FMR", "RR", "PIR", "RRE", "RTE"}
    assert list(res["scenes"]) == ["synth"]
    assert res["pairs"] and res["mean"]["num_pairs"] == len(res["pairs"])
    for p in res["pairs"]:
        assert 0.0 <= p["RR"] <= 1.0 and p["scene"] == "synth"
        assert p["PIR"] is None or 0.0 <= p["PIR"] <= 1.0
        assert p["RMSE"] is None or math.isfinite(p["RMSE"])
    assert res["variant"] == "M8" and res["checkpoint"] == str(ckpt)
    assert (tmp_path / "pics" / "rmse.png").stat().st_size > 1000
    assert (tmp_path / "pics" / "corr_1.png").stat().st_size > 1000


def test_eval_rejects_wrong_variant_and_missing_checkpoint(synth_root, tmp_path, capsys):
    cfg = apply_overrides(make_config("live", "M1"), TINY_OVERRIDES)
    ckpt = save_checkpoint(tmp_path / "m1.pt", A2SI(cfg), cfg)
    common = ["--dataset", "synthetic", "--root", str(synth_root), "--json",
              str(tmp_path / "x.json"), "--quiet"]
    assert eval_main(common + ["--checkpoint", str(ckpt), "--variant", "M8"]) == 2
    assert "is variant M1" in capsys.readouterr().err
    assert eval_main(common + ["--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "not found" in capsys.readouterr().err


def test_eval_inference_overrides_reach_the_registrar_and_weights_stay_fixed(synth_root, tmp_path,
                                                                           capsys):
    torch.set_num_threads(1)
    cfg = apply_overrides(make_config("live", "M8"), TINY_OVERRIDES)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", A2SI(cfg), cfg)
    out_json = tmp_path / "eval.json"
    common = ["--dataset", "synthetic", "--root", str(synth_root), "--fragment-frames", "6",
              "--image-stride", "6", "--checkpoint", str(ckpt), "--max-pairs", "1",
              "--cache-dir", str(tmp_path / "cache"), "--quiet", "--json", str(out_json)]
    assert eval_main(common + ["--set", "pnp.iterations=777",
                               "--set", "matching.coarse_topk=2"]) == 0
    res = json.loads(out_json.read_text())
    assert res["config"]["pnp"]["iterations"] == 777
    assert res["config"]["matching"]["coarse_topk"] == 2
    assert res["overrides"] == ["pnp.iterations=777", "matching.coarse_topk=2"]
    capsys.readouterr()
    assert eval_main(common + ["--set", "point.max_points=10"]) == 2
    assert "point.max_points=10" in capsys.readouterr().err
    assert eval_main(common + ["--set", "pnp.nope=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
