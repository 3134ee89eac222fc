"""Figures of one range-profile scan match (paper A Figs. 6, 10) and of the NEES study."""

import math
from pathlib import Path

import numpy as np

from ..scan_matching import MatchSolution, predicted_view
from ..sensors import AbstractSensorModel, RangeProfile


def _ellipse(mean, cov, n_std=1.0, num=100):
    w, v = np.linalg.eigh(np.asarray(cov))
    t = np.linspace(0, 2 * np.pi, num)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (np.asarray(mean)[:, None] + v @ (n_std * np.sqrt(np.clip(w, 0, None))[:, None] * circle)).T


def plot_scan_match(
    current: RangeProfile,
    previous: RangeProfile,
    result: MatchSolution,
    *,
    sensor: AbstractSensorModel,
    truth=None,
    max_gap: float = 200.0,
    gap_ratio: float = 0.1,
    path: str | Path | None = None,
):
    """Four panels: the range profiles and the predicted view at the estimate (paper A
    Fig. 6), the Diff lattice and the response lattice at the best θ (Fig. 10 b–c) with the
    estimated Gaussian's 1σ/2σ ellipses, and the response's θ marginal.

    Args:
        current, previous: the matched profiles.
        result: the `MatchSolution`.
        sensor: the sensor model (for the predicted view).
        truth: optional true pose `(3,)`, marked on the lattice panels.
        max_gap, gap_ratio: same-surface threshold for the predicted view.
        path: where to save the PNG (optional).

    Returns:
        The matplotlib figure.
    """
    import jax.numpy as jnp
    import matplotlib

    if path is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    view = predicted_view(
        previous, result.mean[:2], result.mean[2], sensor=sensor,
        max_gap=jnp.asarray(max_gap, result.mean.dtype), gap_ratio=gap_ratio,
    )  # fmt: skip
    bearings = np.degrees(np.asarray(current.bearings))
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    mask = lambda p: np.where(np.asarray(p.valid), np.asarray(p.values), np.nan)
    ax.plot(bearings, mask(previous), ".", ms=3, color="0.6", label="previous RP")
    ax.plot(bearings, mask(current), ".", ms=3, label="current RP")
    ax.plot(bearings, mask(view), "-", lw=1, label="predicted view at the estimate")
    ax.set_xlabel("bearing (deg)")
    ax.set_ylabel("measurement")
    ax.set_title("range profiles")
    ax.legend(fontsize=8)

    lattice = result.lattice
    pos = np.asarray(lattice.positions)
    it = int(np.unravel_index(np.argmin(np.asarray(result.diff)), result.diff.shape)[2])
    diff = np.asarray(result.diff)[:, :, it]
    resp = np.asarray(result.response).sum(axis=2)
    for ax, img, title in (
        (axes[0, 1], diff, f"Diff at θ offset {math.degrees(float(lattice.theta_offsets[it])):+.1f}°"),
        (axes[1, 0], resp, "response (summed over θ)"),
    ):
        sc = ax.scatter(pos[..., 0].ravel(), pos[..., 1].ravel(), c=img.ravel(), s=120,
                        marker="s", cmap="viridis_r" if "Diff" in title else "viridis")  # fmt: skip
        fig.colorbar(sc, ax=ax)
        for n in (1.0, 2.0):
            e = _ellipse(np.asarray(result.mean[:2]), np.asarray(result.covariance[:2, :2]), n)
            ax.plot(e[:, 0], e[:, 1], "r-" if n == 1 else "r:", lw=1)
        ax.plot(*np.asarray(result.mean[:2]), "r+", ms=12, label="estimate")
        if truth is not None:
            ax.plot(*np.asarray(truth[:2]), "kx", ms=10, label="truth")
        ax.set_aspect("equal")
        ax.set_xlabel("x (previous frame)")
        ax.set_ylabel("y")
        ax.set_title(title)
        ax.legend(fontsize=8)
    ax = axes[1, 1]
    th = np.degrees(np.asarray(lattice.theta_centre + lattice.theta_offsets))
    ax.bar(th, np.asarray(result.response).sum(axis=(0, 1)), width=0.8 * (th[1] - th[0]))
    sd = math.degrees(math.sqrt(float(result.covariance[2, 2])))
    ax.axvline(math.degrees(float(result.mean[2])), color="r", label=f"estimate ± {sd:.2f}°")
    if truth is not None:
        ax.axvline(math.degrees(float(truth[2])), color="k", ls="--", label="truth")
    ax.set_xlabel("θ (deg)")
    ax.set_title("response, θ marginal")
    ax.legend(fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def plot_nees_study(rows: list[dict], num_trials: int, path: str | Path):
    """Mean NEES per scene and method against the 95 % band of the mean (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..experiments import nees_band

    lo, hi = nees_band(num_trials)
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        vals = [next(r["mean_nees"] for r in rows if r["scene"] == s and r["method"] == m)
                for s in scenes]  # fmt: skip
        ax.bar(np.arange(len(scenes)) + k * width, vals, width, label=m)
    ax.axhspan(lo, hi, color="0.85", label=f"95 % band ({num_trials} trials)")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(scenes)) + 0.4 - width / 2, scenes)
    ax.set_ylabel("mean NEES (3 dof)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
