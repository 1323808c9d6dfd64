"""`nord-verl eval-navsim DUMP`: PDMS table (NC, DAC, DDC, TTC, EP, C, best-of-N) as Markdown, CSV and JSON."""

from __future__ import annotations

import argparse

from nord_verl.eval.common import add_common_arguments, load_tokenizer, print_results, run_eval, write_outputs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--best-of", type=int, default=6, metavar="N",
                        help="best-of-N oracle over each scene's first N answers by PDMS (paper: 6; 1 = off; default: 6)")
    parser.add_argument("--scene-store", default=None, metavar="PATH",
                        help="scene store of the evaluated split, for samples whose extra_info names no scene file")
    parser.add_argument("--scene-dir", default=None, metavar="DIR",
                        help="directory of '<token>.json' nord scenes, as an alternative to --scene-store")


def main(args: argparse.Namespace) -> int:
    from nord_verl.eval.tables import navsim_summary, navsim_table, per_sample_rows, token_counts

    kwargs = {k: v for k, v in (("scene_store", args.scene_store), ("scene_dir", args.scene_dir)) if v}
    run = run_eval(args, "navsim", kwargs)
    info, scored = run.info, run.scored
    tokens = token_counts(scored, load_tokenizer(args), [s.texts for s in run.samples])
    summary = {**info, **navsim_summary(scored, args.best_of, tokens)}
    table = navsim_table(summary, args.name)
    keys = ("score", "format", "length", "pdm_score", "nc", "dac", "ddc", "ttc", "ep", "comfort")
    paths = write_outputs(run.out, "navsim", table, per_sample_rows(scored, keys, args.best_of), summary)
    print_results(table, info, paths, cause="different codebook or scenes?")
    return 0
