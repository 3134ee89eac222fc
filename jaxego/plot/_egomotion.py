"""Paper A Fig. 11: trajectories of the corridor experiment."""

from pathlib import Path

import numpy as np


def plot_corridor_experiment(result: dict, path: str | Path):
    """Lateral vs forward position (mm, robot's first frame: x forward, y left) for truth,
    dead reckoning, the proposed method (with 1σ lateral error bars) and [7]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 7))
    style = {"truth": "k-", "dead reckoning": "C3--", "proposed": "C0-o",
             "without_uncertainty": "C2-s"}  # fmt: skip
    label = {"without_uncertainty": "without uncertainty [7]", "proposed": "proposed"}
    for name, st in style.items():
        p = result[name]
        ax.plot(-p[:, 1], p[:, 0], st, ms=3, label=label.get(name, name))
    p, c = result["proposed"], result["proposed cov"]
    sd = np.sqrt(np.clip(c[:, 1, 1], 0, None))
    ax.errorbar(-p[:, 1], p[:, 0], xerr=sd, fmt="none", ecolor="C0", alpha=0.5)
    ax.set_xlabel("lateral position (mm)")
    ax.set_ylabel("forward position (mm)")
    ax.set_title("corridor, odometry error injected (paper A Fig. 11)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
