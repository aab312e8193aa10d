"""Where Rewards-Only learns the reward: the frozen guide's states or the pretrained model's own
posterior (with and without redrawing the paths given the rewards), on a known-good environment
model whose reward net is reset. Prints one line per (rewarded episodes, states).

    python research/probe_rewards_only.py --out runs/probe_ro

Measured: docs/findings.md#where-rewards-only-learns-the-reward.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from delip_pyro.data import collect_random
from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.training import TrainConfig, Trainer
from delip_pyro.testing import reward_free_reference_checkpoint

ARMS = {"guide": {"reward_states": "guide"}, "posterior, reward-free": {"reward_redraw_steps": 0}, "posterior, redrawn": {}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[25, 100, 400])
    p.add_argument("--out", default="runs/probe_ro")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pre = out / "pre.pt"
    reward_free_reference_checkpoint(pre, collect_random(300, seed=0, n_steps=100), batch_size=100)
    held = collect_random(200, seed=99, n_steps=100)
    for n in args.sizes:
        rewarded = collect_random(n, seed=7, n_steps=100)
        for arm, kw in ARMS.items():
            t0 = time.perf_counter()
            ck = out / f"ro_{n}.pt"
            s = Trainer(rewarded, ck, seed=1, config=TrainConfig(mode="rewards-only", **kw), pretrained=pre, progress=False, force=True).run()
            model, guide, _ = load_model_and_guide(ck)
            r = evaluate_model(model, guide, held, DiagnosticConfig(iwae_particles=0, k_steps=(1,)), seed=0)
            print(f"{n} episodes, {arm}: goal {r['goal_reward_found']}, walls {r['wall_penalties_found']}, reward MAE {r['reward_mae']:.3f}, "
                  f"open reward {r['goal_reward_peak']:.2f} in the goal window / {r['open_reward_max_elsewhere']:.2f} elsewhere, "
                  f"{s['steps']} steps, {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
