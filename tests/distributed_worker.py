"""Run by tests/test_distributed.py under torchrun (two CPU processes, gloo): the split and gather
helpers of warpdrr.distributed, then a batch of register cases spread over the processes. Rank 0
saves what it gathered to the file named by the first argument."""

import sys

import torch

import warpdrr
from warpdrr import distributed
from warpdrr.register import Schedule

context = distributed.setup("cpu")
shares = distributed.gather(list(distributed.shard(7, context)), context)
word = distributed.broadcast("from rank 0" if context.is_root else None, context)
volume = warpdrr.pelvis_phantom(2, shape=24)
geometry = warpdrr.Geometry.paper(step=3.0).with_detector(24)
truth = warpdrr.sample_poses(5, "gao", torch.Generator().manual_seed(3)) * 0.3
target = warpdrr.render(volume, truth, geometry)
result = distributed.register(volume, target, geometry, torch.zeros(5, 6), "intensity", context=context,
                              similarity="grad_ncc", schedule=Schedule(max_iters=15), truth=truth)
if context.is_root:
    torch.save({"shares": shares, "word": word, "world": context.world_size, "result": result}, sys.argv[1])
else:
    assert result is None and shares is None
distributed.teardown(context)
