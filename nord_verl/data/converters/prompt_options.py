"""The prompt settings of the converter commands (`--vocab-size`, `--codebook`), checked before any work starts."""

from __future__ import annotations

import argparse

from nord_verl.data.prompt import PromptConfig, get_codebook


def prompt_config(args: argparse.Namespace) -> PromptConfig:
    """The :class:`PromptConfig` of ``--vocab-size`` / ``--codebook``, with its codebook loaded.

    Raises ``ValueError`` naming the flag when the codebook cannot be loaded, so that a typo
    fails at start-up instead of after hours of conversion.
    """
    flag = f"--codebook {args.codebook}" if args.codebook else f"--vocab-size {args.vocab_size}"
    try:
        config = PromptConfig(vocab_size=args.vocab_size, codebook_path=str(args.codebook) if args.codebook else None)
        get_codebook(config)
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{flag}: {error}") from None
    return config
