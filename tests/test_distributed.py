"""warpdrr.distributed: the split of cases, the gather on rank 0 and a batch of register cases spread
over two CPU processes launched by torchrun (gloo), against one process registering them all."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import warpdrr
from warpdrr import distributed
from warpdrr.register import Schedule


@pytest.mark.parametrize("n, world", [(7, 2), (2, 3), (0, 2), (10, 4), (5, 1)])
def test_shards_cover_every_item_once_in_order(n, world):
    parts = [distributed.shard(n, distributed.Context(r, world, r, torch.device("cpu"))) for r in range(world)]
    assert [i for part in parts for i in part] == list(range(n))
    assert max(len(p) for p in parts) - min(len(p) for p in parts) <= 1


def test_one_process_without_torchrun_is_a_world_of_one(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    context = distributed.setup("cpu")
    assert (context.rank, context.world_size, context.is_root) == (0, 1, True)
    assert distributed.gather("x", context) == ["x"] and distributed.broadcast(3, context) == 3
    volume = warpdrr.pelvis_phantom(2, shape=24)
    geometry = warpdrr.Geometry.paper(step=3.0).with_detector(24)
    target = warpdrr.render(volume, torch.zeros(2, 6), geometry)
    with pytest.raises(ValueError, match="does not trace"):
        distributed.register(volume, target, geometry, torch.zeros(2, 6), context=context, trace="x.rrd")
    with pytest.raises(ValueError, match="one row per case"):
        distributed.register(volume, target, geometry, torch.zeros(6), context=context)


def test_register_spread_over_two_processes_equals_one_process(tmp_path):
    out = tmp_path / "gathered.pt"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                          os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    worker = Path(__file__).with_name("distributed_worker.py")
    run = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", str(worker), str(out)],
        env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    got = torch.load(out, weights_only=False)
    assert got["world"] == 2 and got["word"] == "from rank 0"
    assert got["shares"] == [[0, 1, 2, 3], [4, 5, 6]]
    spread = got["result"]

    volume = warpdrr.pelvis_phantom(2, shape=24)
    geometry = warpdrr.Geometry.paper(step=3.0).with_detector(24)
    truth = warpdrr.sample_poses(5, "gao", torch.Generator().manual_seed(3)) * 0.3
    target = warpdrr.render(volume, truth, geometry)
    alone = warpdrr.register(volume, target, geometry, torch.zeros(5, 6), "intensity", similarity="grad_ncc",
                             schedule=Schedule(max_iters=15), truth=truth)
    assert len(spread) == 5 and spread.status == alone.status
    assert torch.equal(spread.pose, alone.pose) and torch.equal(spread.iterations, alone.iterations)
    assert all(torch.equal(a, b) for a, b in zip(spread.losses, alone.losses))
    assert torch.equal(spread.errors["mtre"], alone.errors["mtre"])
