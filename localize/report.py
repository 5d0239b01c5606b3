"""Paper-style tables (Markdown, rich) and PNG figures of an evaluation and a localisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..datasets.io import atomic_write_bytes, atomic_write_with
from .evaluate import Evaluation
from .metrics import PAPER, ErrorStats

REGION_NAMES = {"1": "1 flat", "2": "2 concave", "3": "3 convex", "4": "4 strongly curved", "overall": "all"}


def _row(name: str, s: ErrorStats) -> str:
    return (f"| {name} | {s.n} | {s.mae_x_mm:.3f} | {s.mae_y_mm:.3f} | {s.mae_z_mm:.3f} | {s.mae_t_mm:.3f} | "
            f"{s.min_t_mm:.3f} | {s.max_t_mm:.3f} | {s.axis_err_mean_deg:.2f} | {100 * s.coverage95:.0f} % |")


def markdown_tables(ev: Evaluation) -> str:
    head = ("| region | n | MAE X (mm) | MAE Y (mm) | MAE Z (mm) | translation MAE (mm) | min (mm) | max (mm) "
            "| probe axis (deg) | in 95 % ellipsoid |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = ["## Table 1: repeat positioning (each target from >= 10 camera-pose sets)", "", head]
    for k, s in ev.repeat.items():
        lines.append(_row(REGION_NAMES.get(k, k), s))
    # the paper's X, Y, Z are its worst region's MAE, its translation MAE is over all
    lines.append(f"| paper (X, Y, Z: its worst region) | - | {PAPER['mae_x_mm']:.3f} | {PAPER['mae_y_mm']:.3f} | {PAPER['mae_z_mm']:.3f} | "
                 f"{PAPER['mae_t_mm']:.3f} | {PAPER['min_t_mm']:.3f} | {PAPER['max_t_mm']:.3f} | - | - |")
    # the repeat runs share one calibration and one planning CT, whose errors move every run alike
    lines += ["", "The repeat runs of one session share its calibration and its CT, so their errors, and whether "
              "they fall inside the 95 % ellipsoids, are correlated: the share inside is a session's, not that "
              "of independent trials."]
    lines += ["", "## Table 2: random positioning (random skin points)", "",
              "| point | error X (mm) | error Y (mm) | error Z (mm) | translation (mm) | 95 % radius (mm) |",
              "|---|---|---|---|---|---|"]
    for i, r in enumerate(ev.random_rows):
        e = r["err_mm"]
        lines.append(f"| {i + 1} | {e[0]:+.3f} | {e[1]:+.3f} | {e[2]:+.3f} | {r['err_t_mm']:.3f} | {r['radius95_mm']:.3f} |")
    lines.append(f"| max (ours) | | | | {ev.random.max_t_mm:.3f} | |")
    lines.append(f"| max (paper) | | | | {PAPER['random_max_mm']:.3f} | |")
    t = ev.tumour
    lines += ["", f"Tumour centroid over the repeat runs: translation MAE {t.mae_t_mm:.3f} mm, max {t.max_t_mm:.3f} mm, "
              f"{100 * t.coverage95:.0f} % inside the 95 % ellipsoid.", ""]
    lines += [f"warning: {w}" for w in getattr(ev, "warnings", [])]   # on the console and in report.md
    return "\n".join(lines)


def write_report(out_dir: Path, ev: Evaluation, extra_md: str = "") -> Path:
    md = "# ugrt evaluation\n\n" + markdown_tables(ev) + ("\n" + extra_md if extra_md else "")
    return atomic_write_bytes(Path(out_dir) / "report.md", md.encode())


def plot_errors(out_dir: Path, ev: Evaluation) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in ev.rows if "failed" not in r]
    out = []
    if not rows:
        return out
    regions = sorted({r["region"] for r in rows})
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.boxplot([[r["err_t_mm"] for r in rows if r["region"] == g] for g in regions])
    ax.set_xticks(range(1, len(regions) + 1), [REGION_NAMES.get(str(g), str(g)) for g in regions])
    ax.axhline(PAPER["mae_t_mm"], color="tab:red", ls="--", label=f"paper MAE {PAPER['mae_t_mm']} mm")
    ax.set_ylabel("translation error (mm)")
    ax.set_title("Repeat positioning error per region")
    ax.legend()
    fig.tight_layout()
    out.append(atomic_write_with(Path(out_dir) / "errors_per_region.png", lambda p: fig.savefig(p, dpi=120)))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 5))
    pred = np.array([r["radius95_mm"] for r in rows])
    act = np.array([r["err_t_mm"] for r in rows])
    ax.scatter(pred, act, s=12)
    lim = max(pred.max(), act.max()) * 1.1
    ax.plot([0, lim], [0, lim], "k--", lw=1, label="actual = predicted 95 % radius")
    ax.set_xlim(0, lim)
    ax.set_ylim(0, lim)
    ax.set_xlabel("predicted 95 % radius (mm)")
    ax.set_ylabel("actual error (mm)")
    ax.set_title("Predicted vs actual error")
    ax.legend()
    fig.tight_layout()
    out.append(atomic_write_with(Path(out_dir) / "predicted_vs_actual.png", lambda p: fig.savefig(p, dpi=120)))
    plt.close(fig)
    return out


def plot_model(path: Path, loc, max_points: int = 20000) -> Path:
    """The multimodal model: CT surface and stitched RGBD in base, tumour, targets and probe axes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..robot.transforms import apply_T

    reg = loc.registration
    rng = np.random.default_rng(0)
    ct = apply_T(reg.T_base_ct, reg.ct_model.points_ct)
    scan = reg.body_cloud_base
    ct = ct[rng.choice(len(ct), size=min(max_points, len(ct)), replace=False)]
    scan = scan[rng.choice(len(scan), size=min(max_points, len(scan)), replace=False)]
    fig = plt.figure(figsize=(10, 5))
    for k, (elev, azim) in enumerate([(60, -60), (10, -90)]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(*ct.T, s=0.2, c="tab:blue", alpha=0.3, label="CT surface")
        ax.scatter(*scan.T, s=0.2, c="tab:orange", alpha=0.3, label="stitched RGBD")
        if loc.tumor is not None:
            ax.scatter(*loc.tumor.base_m, s=60, c="red", marker="*", label="tumour")
        for t in loc.targets:
            ax.scatter(*t.base_m, s=20, c="k")
            a = t.base_m + 0.05 * t.normal_base
            ax.plot(*np.stack([a, t.base_m]).T, c="green", lw=2)
        ax.view_init(elev, azim)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_box_aspect((np.ptp(ct[:, 0]), np.ptp(ct[:, 1]), np.ptp(ct[:, 2])))
        if k == 0:
            leg = ax.legend(loc="upper left", fontsize=7)
            for h in leg.legend_handles:  # the clouds' 0.2-pt markers would vanish in the legend
                h.set_sizes([20])
    fig.suptitle("Multimodal model in the robot base frame (green: probe axes)")
    fig.tight_layout()
    p = atomic_write_with(Path(path), lambda q: fig.savefig(q, dpi=110))
    plt.close(fig)
    return p
