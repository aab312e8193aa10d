"""The model-quality figure: predicted against true signals and rewards along the true position."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_path


def plot_diagnostic(result: dict, path: str | Path, title: str = "") -> Path:
    """The paper's figure: predicted vs true signals (left, right, door) and rewards per action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = result["grid"]
    x = np.array(g["x"])
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    op, ot = np.array(g["observation_predicted"]), np.array(g["observation_true"])
    for i, (name, c) in enumerate(zip(("left", "right", "door"), ("C0", "C1", "C2"))):
        axes[0].plot(x, ot[:, i], color=c, ls="--", lw=1)
        axes[0].plot(x, op[:, i], color=c, label=f"{name} (predicted)")
    axes[0].set_ylabel("signal")
    axes[0].set_title(title or f"doors found {result['doors_found']}/4, goal reward found {result['goal_reward_found']}")
    axes[0].legend(fontsize=8)
    rp, rt = np.array(g["reward_predicted"]), np.array(g["reward_true"])
    for i, (name, c) in enumerate(zip(("left", "right", "open"), ("C0", "C1", "C3"))):
        axes[1].plot(x, rt[:, i], color=c, ls="--", lw=1)
        axes[1].plot(x, rp[:, i], color=c, label=f"E[r | {name}] (predicted)")
    axes[1].set_xlabel("true position (latent aligned by a monotone map); dashed: ground truth")
    axes[1].set_ylabel("expected reward")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path
