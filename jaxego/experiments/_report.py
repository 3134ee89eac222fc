"""Tables of the reproductions: CSV and Markdown next to the papers' findings."""

import csv
from pathlib import Path

import numpy as np

from ._registration_study import RegistrationStudy, study_table_rows


def write_registration_tables(study: RegistrationStudy, out_dir: str | Path) -> list[Path]:
    """Write `registration_study.csv` and `registration_study.md`; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = study_table_rows(study)
    csv_path = out / "registration_study.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    md_path = out / "registration_study.md"
    md_path.write_text(registration_markdown(study))
    return [csv_path, md_path]


def registration_markdown(study: RegistrationStudy) -> str:
    """Markdown report: per-σ² tables and the paper's claims checked against the numbers."""
    lines = [
        "# Paper B Monte Carlo study (reproduced)",
        "",
        f"{study.num_trials} trials per cell; motion T = (100, 120, 500) mm, R = (1, 1, 5)° Euler; "
        f"BumbleBee camera. Compile {study.compile_seconds:.1f} s, run {study.run_seconds:.1f} s.",
        "",
    ]
    for i, var in enumerate(study.pixel_variances):
        lines += [f"## Pixel noise variance {var:g} px²", ""]
        for title, values, fmt in [
            ("Mean translation error (mm)", study.mean_translation_error, "{:.2f}"),
            ("Mean rotation error (deg)", study.mean_rotation_error, "{:.3f}"),
            ("Mean RMS residual (mm)", study.mean_residual, "{:.1f}"),
            ("Translation MSE / tr(CRLB)", study.mse_over_crlb_translation, "{:.2f}"),
            ("Rotation MSE / tr(CRLB)", study.mse_over_crlb_rotation, "{:.2f}"),
            ("Mean NEES of the returned 6×6 covariance (consistent: 6)", study.mean_nees, "{:.1f}"),
        ]:
            lines += [
                f"**{title}**",
                "",
                "| n | " + " | ".join(study.methods) + " |",
                "|---|" + "---|" * len(study.methods),
            ]
            for j, n in enumerate(study.point_counts):
                lines.append(f"| {n} | " + " | ".join(fmt.format(v) for v in values[i, j]) + " |")
            lines.append("")
        lines += [
            "√tr(CRLB) translation (mm): "
            + ", ".join(
                f"n={n}: {c:.2f}" for n, c in zip(study.point_counts, study.crlb_translation[i])
            ),
            "",
        ]
    lines += ["## Paper B's findings, checked", ""] + [f"- {c}" for c in check_paper_claims(study)]
    return "\n".join(lines) + "\n"


def check_paper_claims(study: RegistrationStudy) -> list[str]:
    """The paper's qualitative claims, each with what our numbers say."""
    idx = {m: k for k, m in enumerate(study.methods)}
    out = []

    def col(name, arr):
        return arr[..., idx[name]] if name in idx else None

    eu, ml = "euclidean", "ml (paper GN)"
    if eu in idx and ml in idx:
        for what, arr in [
            ("translation", study.mean_translation_error),
            ("rotation", study.mean_rotation_error),
        ]:
            frac = np.mean(col(ml, arr) < col(eu, arr))
            out.append(
                f"ML (paper's solver) beats Euclidean in {what} in {100 * frac:.0f} % of cells "
                "(paper: ML best in translation and rotation)."
            )
    ma = "mahalanobis (paper GN)"
    if eu in idx and ma in idx:
        ratio = np.median(
            col(ma, study.mean_translation_error) / col(eu, study.mean_translation_error)
        )
        rot = np.mean(col(ma, study.mean_rotation_error) < col(eu, study.mean_rotation_error))
        out.append(
            f"Mahalanobis / Euclidean translation error: median ratio {ratio:.2f} (paper: ≈ equal); "
            f"Mahalanobis better in rotation in {100 * rot:.0f} % of cells (paper: better)."
        )
    n = study.point_counts
    if len(n) > 1 and np.any(n >= 150):
        j150 = int(np.argmin(np.abs(n - 150)))
        drop = 1 - study.mean_translation_error[:, -1] / study.mean_translation_error[:, j150]
        out.append(
            f"From n={n[j150]} to n={n[-1]} the translation error drops by a further "
            f"{100 * np.median(drop):.0f} % (median over methods; paper: little change beyond ~150)."
        )
    for name in ("ml (joint)", "ml (image space)"):
        if name in idx:
            r = col(name, study.mse_over_crlb_translation)
            out.append(
                f"{name}: translation MSE/CRLB from {r.min():.2f} to {r.max():.2f} "
                f"(first cell {r[0, 0]:.2f}, last cell {r[-1, -1]:.2f})."
            )
    return out
