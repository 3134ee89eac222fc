"""Figures of paper B's Monte Carlo study (its Figs. 1–3) plus the efficiency plot."""

from pathlib import Path

from ..experiments import RegistrationStudy


def plot_registration_study(study: RegistrationStudy, out_dir: str | Path) -> list[Path]:
    """Write `fig1_residual.png`, `fig2_translation_error.png`, `fig3_rotation_error.png` and
    `fig4_mse_over_crlb.png` into `out_dir`; returns their paths.

    Figs. 1–3 follow paper B: mean RMS residual (mm), mean translation error (mm) and mean
    rotation error (deg) against the number of points, one line per method and pixel noise
    level; Figs. 2–3 add the CRLB (root of the bound's trace, dotted). Fig. 4 shows the
    efficiency MSE / tr(CRLB) (1 = efficient).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = study.point_counts
    styles = ["-", "--"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    paths = []

    def lines(ax, values, crlb=None):
        for i, var in enumerate(study.pixel_variances):
            for k, name in enumerate(study.methods):
                ax.plot(
                    n,
                    values[i, :, k],
                    styles[i % 2],
                    color=colors[k % len(colors)],
                    marker=".",
                    label=f"σ²={var:g}, {name}",
                )
            if crlb is not None:
                ax.plot(n, crlb[i], ":", color="k", label=f"σ²={var:g}, √tr CRLB")
        ax.set_xlabel("number of points")
        ax.grid(alpha=0.3)

    specs = [
        (
            "fig1_residual.png",
            study.mean_residual,
            None,
            "mean residual (mm)",
            "Fig. 1: residual error",
        ),
        (
            "fig2_translation_error.png",
            study.mean_translation_error,
            study.crlb_translation,
            "mean translation error (mm)",
            "Fig. 2: translation error",
        ),
        (
            "fig3_rotation_error.png",
            study.mean_rotation_error,
            study.crlb_rotation_deg,
            "mean rotation error (deg)",
            "Fig. 3: rotation error",
        ),
    ]
    for fname, values, crlb, ylabel, title in specs:
        fig, ax = plt.subplots(figsize=(8, 5.5))
        lines(ax, values, crlb)
        ax.set_ylabel(ylabel)
        if fname != "fig1_residual.png":
            ax.set_yscale("log")
        ax.set_title(f"{title} ({study.num_trials} trials per point)")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)
        paths.append(out / fname)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, values, label in [
        (axes[0], study.mse_over_crlb_translation, "translation"),
        (axes[1], study.mse_over_crlb_rotation, "rotation"),
    ]:
        lines(ax, values)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_yscale("log")
        ax.set_title(f"MSE / tr(CRLB), {label}")
    axes[0].set_ylabel("efficiency ratio (1 = efficient)")
    axes[1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "fig4_mse_over_crlb.png", dpi=120)
    plt.close(fig)
    paths.append(out / "fig4_mse_over_crlb.png")
    return paths
