"""Where does a pretrained model's reward-free posterior put the rewarded steps, and where did a fit put the reward?

For one paper-preset cell (its rewarded episodes, drawn as the sweep draws them), the pretrained
model's reward-free posterior paths (``PATHS`` per episode, exact on the grid) are binned along the latent.
Per bin it prints the states of the rewarded "open" steps, of the unrewarded ones, and the "open"
reward of each fitted checkpoint given. Regions of the latent that hold rewarded opens are listed
with their share: a posterior that cannot tell two doors apart puts the goal's opens in two regions,
and the reward fit then has two places to put the reward. The true positions are read only to print
where each latent bin lies in the corridor.

    python research/probe_reward_modes.py --pretrained runs/paper/shared/delip-pretrain-s1 --seed 1 \\
        --variant changed-reward --episodes 400 --fitted runs/paper/cells/changed-reward_delip_n400_s1/model.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from delip_pyro.envs.doors import OPEN
from delip_pyro.experiments import methods
from delip_pyro.experiments.methods import preset
from delip_pyro.experiments.sweep import Cell
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.reward_states import posterior_paths

PATHS = 16  # posterior paths per episode, as the reward fit draws them (TrainConfig.reward_paths)


def open_reward(ckpt: Path, centres: np.ndarray) -> np.ndarray:
    """The fitted model's mean "open" reward at latent points ``centres [B]``."""
    model, _, _ = load_model_and_guide(ckpt)
    s = torch.tensor(centres, dtype=torch.float32)[:, None]
    with torch.no_grad():
        mu, _ = model.reward_params(s, torch.full((len(s),), OPEN))
    return mu.reshape(-1).numpy()


def regions(counts: np.ndarray, min_share: float = 0.01) -> list[tuple[int, int, float]]:
    """Runs of adjacent bins each holding at least ``min_share`` of ``counts``: ``(first, last, share)``."""
    total, out, start = counts.sum(), [], None
    for i, c in enumerate(np.append(counts, 0)):
        if c >= min_share * total and start is None:
            start = i
        elif c < min_share * total and start is not None:
            out.append((start, i - 1, float(counts[start:i].sum() / total)))
            start = None
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrained", required=True, help="a sweep's shared/delip-pretrain-sS folder (holds model.pt)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", default="changed-reward", choices=("rewards-only", "changed-reward"))
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--fitted", nargs="*", default=[], help="Rewards-Only checkpoints of that cell, to print their 'open' reward")
    p.add_argument("--bins", type=int, default=40)
    args = p.parse_args()
    torch.set_num_threads(1)
    pre_path = Path(args.pretrained) / "model.pt"
    if not pre_path.is_file():
        raise SystemExit(f"{pre_path}: not found (a sweep's shared/delip-pretrain-sS folder holds it)")
    data = methods.training_data(Cell(args.variant, "delip", args.episodes, args.seed), preset("paper"))
    model, _, _ = load_model_and_guide(pre_path)
    obs, act, rew = (torch.tensor(a) for a in (data.observations, data.actions, data.rewards))
    paths = posterior_paths(model, obs, act, PATHS, seed=args.seed)[..., 0].permute(0, 2, 1)  # [N, T, M]
    is_open = act == OPEN
    rewarded, unrewarded = paths[is_open & (rew > 0.5)].reshape(-1), paths[is_open & (rew <= 0.5)].reshape(-1)
    edges = np.linspace(float(paths.min()), float(paths.max()), args.bins + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    n_r, _ = np.histogram(rewarded.numpy(), edges)
    n_u, _ = np.histogram(unrewarded.numpy(), edges)
    x = np.repeat(data.positions[:, :, None], PATHS, axis=2).reshape(-1)
    bin_of = np.clip(np.digitize(paths.reshape(-1).numpy(), edges) - 1, 0, args.bins - 1)
    fitted = [open_reward(Path(f), centres) for f in args.fitted]
    print(f"{args.variant}/n{args.episodes}/s{args.seed}: {int((is_open & (rew > 0.5)).sum())} rewarded opens of {int(is_open.sum())}")
    print("latent   true x (sd)  rewarded  unrewarded  " + "  ".join(f"fit{i}" for i in range(len(fitted))))
    for b in range(args.bins):
        xs = x[bin_of == b]
        where = f"{xs.mean():6.1f} ({xs.std():3.1f})" if xs.size else "      -      "
        fits = "  ".join(f"{f[b]:5.2f}" for f in fitted)
        print(f"{centres[b]:7.2f}  {where}  {n_r[b]:8d}  {n_u[b]:10d}  {fits}")
    for first, last, share in regions(n_r):
        sl = slice(first, last + 1)
        xs = x[(bin_of >= first) & (bin_of <= last)]
        frac = n_r[sl].sum() / max(n_r[sl].sum() + n_u[sl].sum(), 1)
        print(f"region [{edges[first]:.1f}, {edges[last + 1]:.1f}): {share:.0%} of the rewarded opens' states, "
              f"rewarded share of its opens {frac:.2f}, true x {xs.mean():.1f} (sd {xs.std():.1f}), "
              + ", ".join(f"fit{i} mean reward {f[sl].mean():.2f}" for i, f in enumerate(fitted)))


if __name__ == "__main__":
    main()
