"""The demo report: ``report.md`` plus PNG plots (matplotlib, Agg backend).

Plots: ``sft_loss.png`` (SFT cross-entropy per step), ``rl_reward.png`` (mean NoRD reward and
mean PDMS of the rollouts per RL step, one line per algorithm), ``group_stats.png`` (group
mean vs group std of every rollout group, and advantage size vs group std, coloured by
step: NoRD's difficulty-bias picture) and ``pdms.png`` (the PDMS table as bars). ``cameras.png`` shows the three views of a few
eval scenes, so a reader sees what the model sees.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("pdms", "PDMS"),
    ("nc", "NC"),
    ("dac", "DAC"),
    ("ddc", "DDC"),
    ("ttc", "TTC"),
    ("ep", "EP"),
    ("comfort", "C"),
    ("length_rate", "8 tokens"),
    ("reward", "reward r"),
)


def pdms_table(evals: dict) -> str:
    """Markdown table of the eval results (values x 100, as NAVSIM reports them)."""
    head = "| planner | " + " | ".join(label for _, label in TABLE_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(TABLE_COLUMNS)
    rows = [head, rule]
    for name, result in evals.items():
        row = result.row()
        rows.append(f"| {name} | " + " | ".join(f"{100 * row[key]:.2f}" for key, _ in TABLE_COLUMNS) + " |")
    return "\n".join(rows)


def sampled_table(sampled: dict) -> str:
    """Markdown table of the sampled evaluation (values x 100)."""
    rows = ["| policy | mean PDMS | best-of-N PDMS | mean reward r | N tokens |", "|---|---:|---:|---:|---:|"]
    for name, result in sampled.items():
        rows.append(f"| {name} | {100 * result.pdms_mean:.2f} | {100 * result.pdms_best_of_n:.2f} | {100 * result.reward_mean:.2f} | {100 * result.length_rate:.2f} |")
    return "\n".join(rows)


def _plot_sft(path: Path, losses: list[float]) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(np.arange(1, len(losses) + 1), losses, color="tab:gray")
    ax.set_xlabel("SFT step")
    ax.set_ylabel("cross-entropy (answer tokens)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_rewards(path: Path, rl_logs: dict, names: dict[str, str]) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for key, logs in rl_logs.items():
        steps = [log.step + 1 for log in logs]
        axes[0].plot(steps, [log.reward_mean for log in logs], marker=".", label=names[key])
        axes[1].plot(steps, [log.driving_mean for log in logs], marker=".", label=names[key])
    axes[0].set_ylabel("mean reward r (rollouts)")
    axes[1].set_ylabel("mean PDMS (rollouts)")
    for ax in axes:
        ax.set_xlabel("RL step")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_group_stats(path: Path, rl_logs: dict, names: dict[str, str]) -> None:
    import matplotlib.pyplot as plt

    columns = max(len(rl_logs), 1)
    fig, axes = plt.subplots(2, columns, figsize=(4.5 * columns, 7.0), squeeze=False)
    for column, (key, logs) in enumerate(rl_logs.items()):
        means = np.concatenate([log.group_means for log in logs])
        stds = np.concatenate([log.group_stds for log in logs])
        scale = np.concatenate([log.group_abs_advantages for log in logs])
        steps = np.concatenate([[log.step + 1] * len(log.group_means) for log in logs])
        top, bottom = axes[0, column], axes[1, column]
        points = top.scatter(means, stds, c=steps, cmap="viridis", s=14)
        top.set_xlabel("group mean reward")
        top.set_ylabel("group std of reward")
        top.set_title(names[key])
        top.set_xlim(-0.02, 1.02)
        fig.colorbar(points, ax=top, label="RL step")
        points = bottom.scatter(stds, scale, c=steps, cmap="viridis", s=14)
        bottom.set_xlabel("group std of reward")
        bottom.set_ylabel("mean |advantage| in the group")
        fig.colorbar(points, ax=bottom, label="RL step")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_pdms(path: Path, evals: dict) -> None:
    import matplotlib.pyplot as plt

    names = list(evals)
    values = [100 * evals[n].pdms for n in names]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    bars = ax.barh(names, values, color=["0.7"] * 3 + ["tab:blue", "tab:orange", "tab:green"][: len(names) - 3])
    ax.bar_label(bars, fmt="%.1f", padding=2)
    ax.set_xlabel("PDMS on the eval split")
    ax.set_xlim(0, 112)
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_cameras(path: Path, image_rows: list[tuple[str, list[str]]]) -> None:
    import matplotlib.pyplot as plt
    from PIL import Image

    fig, axes = plt.subplots(len(image_rows), 1, figsize=(7, 1.3 * len(image_rows)), squeeze=False)
    for ax, (title, paths) in zip(axes[:, 0], image_rows):
        ax.imshow(np.concatenate([np.asarray(Image.open(p)) for p in paths], axis=1))
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(root: Path, summary) -> dict[str, str]:
    """Write the plots and ``report.md`` under ``root``; returns {artifact: path}."""
    import matplotlib

    matplotlib.use("Agg")
    from nord_verl.demo.train import ALGORITHMS

    names = {key: ALGORITHMS[key].name for key in summary.rl_logs}
    artifacts = {
        "sft_loss": root / "sft_loss.png",
        "rl_reward": root / "rl_reward.png",
        "group_stats": root / "group_stats.png",
        "pdms": root / "pdms.png",
        "cameras": root / "cameras.png",
        "report": root / "report.md",
    }
    _plot_sft(artifacts["sft_loss"], summary.sft_losses)
    _plot_rewards(artifacts["rl_reward"], summary.rl_logs, names)
    _plot_group_stats(artifacts["group_stats"], summary.rl_logs, names)
    _plot_pdms(artifacts["pdms"], summary.evals)
    samples = [json.loads(line) for line in (root / "data" / "samples.jsonl").read_text().splitlines()]
    eval_samples = [s for s in samples if s["meta"]["split"] == "eval"][:4]
    _plot_cameras(
        artifacts["cameras"],
        [(f"{s['meta']['family']} (command: {s['command']}, {s['velocity'][0]:.1f} m/s)", [s["images"][c]["path"] for c in ("front_left", "front", "front_right")]) for s in eval_samples],
    )
    rl = summary.config["rl"]
    timing_rows = "\n".join(f"| {k} | {v:.1f} |" for k, v in summary.timings.items())
    change_rows = "\n".join(f"| {names[k]} | {v:.3e} |" for k, v in summary.policy_change.items())
    world = summary.config["world"]
    book = summary.codebook
    text = f"""# nord-verl demo report

Synthetic world: {world['sft']} SFT / {world['rl']} RL / {world['eval']} eval scenes,
codebook of {summary.config['codebook_vocab']} TRAJ tokens ({book.get('n_disc_tokens')} k-disc,
{book.get('n_farthest_point_tokens')} farthest-point, from {book.get('n_segments')} expert segments), tiny Qwen2.5-VL
(hidden {summary.config['model']['hidden_size']}, {summary.config['model']['num_layers']} layers, random init).
SFT: {summary.config['sft']['steps']} steps of batch {summary.config['sft']['batch_size']}.
RL: {rl['steps']} steps x {rl['prompts_per_step']} prompts x group {rl['group_size']},
temperature {rl['temperature']}, lr {rl['lr']}, clip low/high {rl['clip_ratio_low']}/{rl['clip_ratio_high']},
{rl['mini_batches']} mini-batches per step, seed {summary.config['seed']}.

## PDMS on the eval split (x 100; temperature 0.01, one response per scene)

{pdms_table(summary.evals)}

Malformed responses score 0 on every metric. "expert via codebook" is the expert after
encoding to TRAJ tokens and decoding: what perfect imitation of the expert scores with
this codebook.

![PDMS](pdms.png)

## The same policies sampled as in RL ({rl['group_size']} responses per eval scene, temperature {rl['temperature']})

{sampled_table(summary.sampled)}

RL optimises exactly this distribution. Greedy decoding (the table above) reads only its
mode, so it can move much less than these numbers.

## Training curves

![SFT loss](sft_loss.png)

![RL reward](rl_reward.png)

Top: group mean vs group std of the reward of every RL rollout group. Bottom: the size
of the advantages each group received. GRPO divides by the group std, so a near-unanimous
group is pushed as hard as a high-variance one; Dr. GRPO's advantages grow with the
spread of the group (NoRD section 3, difficulty bias):

![group statistics](group_stats.png)

Mean absolute weight change from the SFT model after RL:

| algorithm | mean abs change |
|---|---:|
{change_rows}

## What the model sees

![cameras](cameras.png)

## Wall time (seconds)

| stage | s |
|---|---:|
{timing_rows}
"""
    artifacts["report"].write_text(text)
    return {k: str(v) for k, v in artifacts.items()}
