"""PNG figures of the difficulty-bias analysis (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nord_verl.analysis.difficulty import HIGH_MEAN_MIN, LOW_MEAN_MAX, MID_MEAN_RANGE, TERTILES, GroupStats


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_polarisation(stats: GroupStats, summary: dict, path: Path, label: str) -> Path:
    """Left: group mean vs group std (one dot per group) with the binned mean std as a band.
    Right: histogram of group means, with the paper's three regions shaded."""
    plt = _pyplot()
    edges = np.asarray(summary["bin_edges"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    band = np.array([np.nan if v is None else v for v in summary["mean_std"]])
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    left.scatter(stats.mean, stats.std, s=4, alpha=0.25, color="tab:blue", label="groups")
    filled = np.isfinite(band)  # empty bins have no mean std
    left.plot(centres[filled], band[filled], color="tab:red", lw=2, marker="o", ms=3, label="mean group std per bin")
    left.set(xlabel="group mean reward", ylabel="group std (ddof=1)", title=f"{label}: reward polarisation")
    left.legend(loc="upper right", fontsize=8)
    right.bar(centres, summary["density"], width=np.diff(edges), color="tab:gray", edgecolor="white")
    for lo, hi, colour in ((edges[0], LOW_MEAN_MAX, "tab:red"), (*MID_MEAN_RANGE, "tab:orange"),
                           (HIGH_MEAN_MIN, edges[-1], "tab:green")):
        right.axvspan(lo, hi, color=colour, alpha=0.12)
    right.set(xlabel="group mean reward", ylabel="fraction of groups", title=f"{summary['groups']} groups")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_evolution(summary: dict, path: Path, label: str, max_lines: int = 8) -> Path:
    """Left: density of group means at evenly spaced steps. Right: step x bin heat map."""
    plt = _pyplot()
    steps = np.asarray(summary["steps"])
    density = np.asarray(summary["density"])  # [steps, bins]
    edges = np.asarray(summary["bin_edges"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    picks = np.unique(np.linspace(0, steps.size - 1, min(max_lines, steps.size)).round().astype(int))
    colours = plt.cm.viridis(np.linspace(0, 1, picks.size))
    for colour, i in zip(colours, picks):
        left.plot(centres, density[i], color=colour, lw=1.5, label=f"step {steps[i]}")
    left.axvspan(*MID_MEAN_RANGE, color="tab:orange", alpha=0.12)
    left.set(xlabel="group mean reward", ylabel="fraction of groups", title=f"{label}: group-mean distribution")
    left.legend(fontsize=7, ncol=2)
    image = right.imshow(density.T, origin="lower", aspect="auto", cmap="magma",
                         extent=(steps[0] - 0.5, steps[-1] + 0.5, edges[0], edges[-1]))
    right.set(xlabel="step", ylabel="group mean reward", title="density per step")
    fig.colorbar(image, ax=right, label="fraction of groups")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_tertiles(summary: dict, path: Path, label: str, value_range: tuple[float, float] = (0.0, 1.0)) -> Path:
    """Group mean before vs after, one panel per std tertile, with the y = x line."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), constrained_layout=True, sharex=True, sharey=True)
    points = summary.get("points")
    for k, (axis, name) in enumerate(zip(axes, TERTILES)):
        axis.plot(value_range, value_range, color="black", lw=1, ls="--")
        info = summary.get("tertiles", {}).get(name, {})
        if points is not None:
            mask = np.asarray(points["tertile"]) == k
            axis.scatter(np.asarray(points["mean_before"])[mask], np.asarray(points["mean_after"])[mask],
                         s=6, alpha=0.4, color=("tab:green", "tab:orange", "tab:red")[k])
        improved = info.get("fraction_improved")
        subtitle = "no scenes" if not info.get("scenes") else f"{info['scenes']} scenes, {improved:.0%} improved"
        axis.set(title=f"{name} variance: {subtitle}", xlabel=f"group mean, steps {summary['before_steps']}")
        pad = 0.02 * (value_range[1] - value_range[0])
        axis.set_xlim(value_range[0] - pad, value_range[1] + pad)
        axis.set_ylim(value_range[0] - pad, value_range[1] + pad)
    axes[0].set_ylabel(f"group mean, steps {summary['after_steps']}")
    fig.suptitle(f"{label}: improvement by intra-group variance tertile")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_comparison(comparison: dict, path: Path, field: str) -> Path:
    """Several runs: mean reward per step (left) and mean change of the group mean per variance
    tertile between the two step windows (right; the paper's GRPO vs Dr. GRPO contrast)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    width = 0.8 / max(1, len(comparison))
    for k, (label, run) in enumerate(comparison.items()):
        left.plot(run["steps"], run["mean_reward"], lw=1.5, label=label)
        deltas = [run["tertile_mean_delta"].get(name) for name in TERTILES]
        right.bar(np.arange(len(TERTILES)) + (k - (len(comparison) - 1) / 2) * width,
                  [np.nan if d is None else d for d in deltas], width=width, label=label)
    left.set(xlabel="step", ylabel=f"mean {field}", title="mean reward per step")
    left.legend(fontsize=8)
    right.axhline(0.0, color="black", lw=0.8)
    right.set_xticks(np.arange(len(TERTILES)), [f"{name} variance" for name in TERTILES])
    right.set(ylabel="mean change of group mean", title="improvement by intra-group variance tertile")
    right.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
