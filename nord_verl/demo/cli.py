"""``nord-verl demo``: the whole NoRD pipeline on CPU in minutes, on an embedded synthetic world."""

from __future__ import annotations

import argparse
import dataclasses

from nord_verl.demo.pipeline import DemoConfig, ModelConfig
from nord_verl.demo.train import ALGORITHMS, RLConfig, SFTConfig
from nord_verl.demo.world import WorldSizes

QUICK = dict(sft_scenes=16, rl_scenes=16, eval_scenes=8, sft_steps=40, rl_steps=2, prompts_per_step=2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = DemoConfig()
    parser.add_argument("--out", default=defaults.out, help="output directory: data, codebook, checkpoints, report.md, plots, summary.json (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the world, the model init, SFT and both RL runs (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help=f"a smoke run of well under a minute ({', '.join(f'{k}={v}' for k, v in QUICK.items())}); explicit options still win")
    parser.add_argument("--sft-scenes", type=int, default=None, help=f"scenes in the (deliberately small) SFT split (default: {defaults.world.sft})")
    parser.add_argument("--rl-scenes", type=int, default=None, help=f"scenes in the RL prompt split (default: {defaults.world.rl})")
    parser.add_argument("--eval-scenes", type=int, default=None, help=f"held-out scenes for PDMS before/after RL (default: {defaults.world.eval})")
    parser.add_argument("--sft-steps", type=int, default=None, help=f"SFT optimizer steps (default: {defaults.sft.steps})")
    parser.add_argument("--sft-batch-size", type=int, default=defaults.sft.batch_size, help="SFT batch size (default: %(default)s)")
    parser.add_argument("--sft-lr", type=float, default=defaults.sft.lr, help="SFT peak learning rate, cosine schedule (default: %(default)s)")
    parser.add_argument("--rl-steps", type=int, default=None, help=f"RL steps per algorithm (default: {defaults.rl.steps})")
    parser.add_argument("--prompts-per-step", type=int, default=None, help=f"prompts per RL step (default: {defaults.rl.prompts_per_step})")
    parser.add_argument("--group-size", type=int, default=defaults.rl.group_size, help="responses per prompt (GRPO group; NoRD: 8) (default: %(default)s)")
    parser.add_argument("--rl-lr", type=float, default=defaults.rl.lr, help="RL learning rate, constant (default: %(default)s)")
    parser.add_argument("--mini-batches", type=int, default=defaults.rl.mini_batches, help="optimizer steps per RL step (PPO mini-batches) (default: %(default)s)")
    parser.add_argument("--clip-low", type=float, default=defaults.rl.clip_ratio_low, help="clip_ratio_low of asym_clip (NoRD: 0.2) (default: %(default)s)")
    parser.add_argument("--clip-high", type=float, default=defaults.rl.clip_ratio_high, help="clip_ratio_high of asym_clip (NoRD: 0.1) (default: %(default)s)")
    parser.add_argument("--algorithms", nargs="+", default=list(defaults.algorithms), choices=sorted(ALGORITHMS), help="RL algorithms to run from the same SFT model (default: %(default)s)")
    parser.add_argument("--vocab", type=int, default=defaults.codebook_vocab, help="TRAJ tokens in the codebook built from the training experts (default: %(default)s)")
    parser.add_argument("--hidden-size", type=int, default=defaults.model.hidden_size, help="hidden size of the tiny Qwen2.5-VL language model (default: %(default)s)")
    parser.add_argument("--layers", type=int, default=defaults.model.num_layers, help="decoder layers of the tiny model (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=defaults.threads, help="torch intra-op threads; 1 is fastest on a busy 2-core machine (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    """The DemoConfig an argument namespace asks for (``--quick`` fills unset sizes)."""
    quick = QUICK if args.quick else {}
    defaults = DemoConfig()

    def pick(name: str, default):
        value = getattr(args, name)
        return value if value is not None else quick.get(name, default)

    return DemoConfig(
        out=args.out,
        seed=args.seed,
        world=WorldSizes(sft=pick("sft_scenes", defaults.world.sft), rl=pick("rl_scenes", defaults.world.rl), eval=pick("eval_scenes", defaults.world.eval)),
        codebook_vocab=args.vocab,
        model=ModelConfig(hidden_size=args.hidden_size, num_layers=args.layers),
        sft=dataclasses.replace(SFTConfig(), steps=pick("sft_steps", defaults.sft.steps), batch_size=args.sft_batch_size, lr=args.sft_lr),
        rl=RLConfig(
            steps=pick("rl_steps", defaults.rl.steps),
            prompts_per_step=pick("prompts_per_step", defaults.rl.prompts_per_step),
            group_size=args.group_size,
            lr=args.rl_lr,
            mini_batches=args.mini_batches,
            clip_ratio_low=args.clip_low,
            clip_ratio_high=args.clip_high,
        ),
        algorithms=tuple(args.algorithms),
        threads=args.threads,
        progress=not args.no_progress,
    )


def main(args: argparse.Namespace) -> int:
    from nord_verl.demo.pipeline import run_demo
    from nord_verl.demo.report import pdms_table, sampled_table

    try:
        config = config_from_args(args)
    except ValueError as error:
        raise SystemExit(f"nord-verl demo: {error}") from None
    if args.no_progress:
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()  # also transformers' own "Loading weights" / "Writing model shards" bars
    summary = run_demo(config)
    print()
    print(pdms_table(summary.evals))
    print()
    print(sampled_table(summary.sampled))
    print()
    print(f"wall time {summary.timings['total']:.0f} s; report: {summary.artifacts['report']}")
    return 0
