"""Does this code fit a sweep cell's reward exactly as the sweep did? A Rewards-Only or moved-goal
DELIP cell of the paper preset refitted, and its checkpoint compared with the sweep's, tensor by tensor.

The refit uses the cell's own rewarded episodes, the sweep's pretraining and the sweep's training
settings; only the reward fit runs (no evaluation). It prints the fit's seconds and how many of the
checkpoint's tensors (model, optimiser state, posterior paths) are identical. Run from a checkout of
another commit, it tells whether a change to the fit moved any result.

    python research/probe_reward_fit_identity.py --sweep runs/paper --cell rewards-only/delip/n100/s2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from delip_pyro.checkpoint import load_checkpoint
from delip_pyro.experiments.methods import delip_trainer, preset, training_data
from delip_pyro.experiments.sweep import Cell
from delip_pyro.inference.loading import CHECKPOINT_KIND
from delip_pyro.io import run_metadata


def tensors(state, prefix: str = ""):
    """Every tensor of a nested checkpoint ``state``, by its dotted path."""
    items = state.items() if isinstance(state, dict) else enumerate(state) if isinstance(state, (list, tuple)) else ()
    for k, v in items:
        if torch.is_tensor(v):
            yield f"{prefix}{k}", v
        else:
            yield from tensors(v, f"{prefix}{k}.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep", type=Path, required=True, help="a paper-preset sweep folder with the cell and its pretraining")
    p.add_argument("--cell", required=True, help="e.g. rewards-only/delip/n100/s2 (or changed-reward/...)")
    p.add_argument("--work", type=Path, default=Path("runs/probe_identity"), help="where the refit's checkpoint goes")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args(argv)
    cell = Cell.from_id(args.cell)
    if cell.method != "delip" or cell.variant == "full-env":
        print(f"--cell {args.cell}: needs a Rewards-Only or moved-goal DELIP cell", file=sys.stderr)
        return 2
    theirs = cell.workdir(args.sweep) / "model.pt"
    pretrained = args.sweep / "shared" / f"delip-pretrain-s{cell.seed}" / "model.pt"
    for path in (theirs, pretrained):
        if not path.exists():
            print(f"{path}: not found; --sweep must hold the finished cell and its pretraining", file=sys.stderr)
            return 2
    config = preset("paper", **{k: v for k, v in json.loads((args.sweep / "sweep.json").read_text())["config"].items()
                                if k.startswith("delip_")})
    ours = cell.workdir(args.work) / "model.pt"
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    delip_trainer(training_data(cell, config), ours, cell.seed, config, "rewards-only", pretrained).run()
    seconds = time.perf_counter() - t0
    a, b = (dict(tensors(load_checkpoint(x, CHECKPOINT_KIND))) for x in (ours, theirs))
    same = sorted(k for k in a if k in b and a[k].shape == b[k].shape and torch.equal(a[k], b[k]))
    differ = sorted((set(a) | set(b)) - set(same))
    print(f"{args.cell}: fit {seconds:.1f} s; {len(same)} of {len(set(a) | set(b))} tensors identical"
          + (f"; differ: {', '.join(differ[:8])}" if differ else ""))
    if args.out:
        args.out.write_text(json.dumps(run_metadata(cell.seed, {"cell": args.cell, "sweep": str(args.sweep)}, fit_seconds=seconds,
                                                    identical=len(same), differ=differ), indent=2) + "\n")
    return 0 if not differ else 1


if __name__ == "__main__":
    raise SystemExit(main())
