"""Figures of paper B's lab test on rendered sequences (its Figs. 5–10) and of stereo runs."""

from pathlib import Path

import numpy as np

from ..experiments import LabCase


def plot_lab_case(case: LabCase, out_dir: str | Path) -> list[Path]:
    """Write `lab_<step>deg_trajectory.png` (x–z plane, every objective vs truth) and
    `lab_<step>deg_errors.png` (per-step translation and rotation errors, as paper B's
    Figs. 7 and 10); returns their paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"lab_{case.step_deg:g}deg"
    true = (np.linalg.inv(case.sequence.poses[0]) @ case.sequence.poses)[:, :3, 3]
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(true[:, 0], true[:, 2], "k.-", lw=2, label="ground truth")
    for obj, pos in case.estimated_positions.items():
        ax.plot(pos[:, 0], pos[:, 2], ".-", ms=3, label=obj)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title(f"Lab circle, {case.step_deg:g}° steps (rendered)")
    p1 = out / f"{tag}_trajectory.png"
    fig.savefig(p1, dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for obj in case.step_length_error:
        axes[0].plot(case.step_length_error[obj], ".-", label=obj)
        axes[1].plot(case.yaw_error[obj], ".-", label=obj)
    axes[0].set_ylabel("step length error (mm)")
    axes[1].set_ylabel("yaw error (°)")
    axes[1].set_xlabel("step")
    axes[0].legend()
    for a in axes:
        a.axhline(0, color="k", lw=0.5)
    p2 = out / f"{tag}_errors.png"
    fig.savefig(p2, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return [p1, p2]


def plot_stereo_trajectories(
    trajectories: dict, out_path: str | Path, *, ground_truth=None, title: str = ""
) -> Path:
    """x–y and x–z views of `{name: Trajectory}` (metres), optionally with ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    items = list(trajectories.items())
    if ground_truth is not None:
        items = [("ground truth", ground_truth)] + items
    for name, traj in items:
        p = 1e3 * np.asarray(traj.positions, np.float64)
        style = "k-" if name == "ground truth" else ".-"
        axes[0].plot(p[:, 0], p[:, 1], style, ms=3, label=name)
        axes[1].plot(p[:, 0], p[:, 2], style, ms=3, label=name)
    axes[0].set_xlabel("x (mm)")
    axes[0].set_ylabel("y (mm)")
    axes[1].set_xlabel("x (mm)")
    axes[1].set_ylabel("z (mm)")
    axes[0].legend()
    fig.suptitle(title)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out_path
