"""Subprocess driver: `train` with the fake model on 64 x 64 synthetic pairs.

Used by the multi-process and checkpoint tests (cheap to compile, same trainer code as
train.py). Writes, into WORKDIR: the usual run files, `indices_<process>.json` (source indices
this process read) and, on process 0, `final.npz` (flattened params, batch_stats, opt_state,
step of the final state).

usage: python tests/helpers/fake_train.py WORKDIR [--steps N] [--bn per_device|global]
         [--coordinator HOST:PORT --num-processes N --process-id I] [--resume]
         [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# run as a script: the tests folder (for `helpers`) and the repository root on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


class RecordingSource:
    """A pair source that remembers which indices it served."""

    def __init__(self, source):
        self.source, self.indices = source, []

    def __len__(self):
        return len(self.source)

    def __getitem__(self, index):
        self.indices.append(int(index))
        return self.source[index]


def flat_state(state) -> dict:
    """{path: host array} of params, batch_stats, opt_state, step (whole global values).

    Every process must call it: leaves split over processes (the ZeRO-sharded optimizer state)
    are all-gathered.
    """
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    def whole(x):
        if x.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    tree = {
        "params": state.params,
        "batch_stats": state.batch_stats,
        "opt_state": state.opt_state,
        "step": state.step,
    }
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): whole(x) for p, x in flat}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("workdir")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--bn", default="per_device")
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--cache", default="", help="persistent compilation cache directory")
    args = p.parse_args()

    import jax

    if args.coordinator:
        jax.distributed.initialize(
            args.coordinator,
            args.num_processes,
            args.process_id,
            initialization_timeout=60,
            heartbeat_timeout_seconds=15,
        )
    import dataclasses

    import numpy as np

    from configs.tiny import get_config
    from helpers.fake_model import FakeOne2Any
    from o2a_jax.config import apply_overrides
    from o2a_jax.data.source_factory import open_source
    from o2a_jax.train import sharding
    from o2a_jax.train.loop import train

    cfg = apply_overrides(
        get_config(),
        [
            f"train.steps={args.steps}",
            "train.checkpoint_every=2",
            "train.log_every=1",
            "train.warmup_steps=0",
            "train.async_checkpoint=false",
            "data.prefetch=0",
            f"train.compile_cache_dir={args.cache}",
        ],
    )
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, bn_stats=args.bn))
    axis = sharding.DATA_AXIS if args.bn == "global" else None
    source = RecordingSource(open_source(cfg.data))
    summary = train(
        cfg, args.workdir, resume=args.resume, source=source, model=FakeOne2Any(bn_axis_name=axis)
    )
    out = Path(args.workdir)
    (out / f"indices_{jax.process_index()}.json").write_text(json.dumps(source.indices))
    flat = flat_state(summary["state"])
    if jax.process_index() == 0:
        np.savez(out / "final.npz", **flat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
