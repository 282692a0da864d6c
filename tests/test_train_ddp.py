"""DDP: two CPU processes (gloo, launched by torchrun) train one step and stay in sync."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json, sys
    import torch
    sys.path.insert(0, {tests!r})
    from _train import TINY_OVERRIDES, synthetic_pairs
    from a2si_core.train.train import (TrainConfig, Trainer, init_distributed,
                                       parameter_checksum)
    torch.set_num_threads(1)
    info = init_distributed("cpu")
    cfg = TrainConfig(variant="M8", epochs=1, iters_per_epoch=1, overrides=TINY_OVERRIDES,
                      keep_epoch_checkpoints=False)
    tr = Trainer(cfg, {run!r}, progress=False, dist_info=info, train_data=synthetic_pairs(2))
    before = parameter_checksum(tr.model)
    out = tr.run()
    with open({out!r} + f".{{info.rank}}", "w") as f:
        json.dump({{"rank": info.rank, "world": info.world_size, "before": before,
                   "after": parameter_checksum(tr.model), "steps": out["global_step"]}}, f)
    torch.distributed.destroy_process_group()
""")


def test_ddp_two_cpu_processes_one_step(tmp_path):
    script = tmp_path / "ddp_step.py"
    result = tmp_path / "result"
    script.write_text(SCRIPT.format(tests=str(REPO / "tests"), run=str(tmp_path / "run"),
                                    out=str(result)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
         "--master_port", str(29500 + os.getpid() % 1000), str(script)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"result.{r}").read_text()) for r in (0, 1)]
    assert [r["world"] for r in ranks] == [2, 2]
    assert all(r["steps"] == 1 for r in ranks)
    # both started from the same seed, took a step, and hold identical weights afterwards
    assert ranks[0]["before"] == ranks[1]["before"]
    assert ranks[0]["after"] != ranks[0]["before"]
    assert ranks[0]["after"] == ranks[1]["after"]
    # rank 0 alone writes the checkpoint and the log, one record per process-step
    assert (tmp_path / "run" / "last.pt").is_file()
    recs = [json.loads(line) for line in
            (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len([r for r in recs if r["kind"] == "train"]) == 1
