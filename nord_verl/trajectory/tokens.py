"""Trajectory token strings: ``TRAJ_0000`` ... ``TRAJ_2047``.

The rules are fixed by DESIGN.md, "Reward rules for malformed output":

- a valid token is ``TRAJ_`` followed by exactly 4 ASCII digits (``[0-9]``, never Unicode
  digits) whose value is below the vocabulary size;
- a valid *occurrence* in text is such a string not preceded by a letter, digit or ``_`` and
  not followed by a digit. ``TRAJ_0010.`` holds one occurrence; ``TRAJ_00010``, ``xTRAJ_0010``
  and ``_TRAJ_0010`` hold none.

"Letter" and "digit" around an occurrence are taken in the Unicode sense (``\\w`` / ``\\d``),
so a token glued to any word character is never counted; the 4 digits of the token itself
must be ASCII.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np

TOKEN_PREFIX = "TRAJ_"
TOKEN_DIGITS = 4
MAX_VOCAB_SIZE = 10**TOKEN_DIGITS  # ids 0000-9999 are expressible with 4 digits

TOKEN_PATTERN = re.compile(r"(?<!\w)TRAJ_([0-9]{4})(?!\d)")
"""Regex of one valid token occurrence; group 1 holds the 4 ASCII digits (no vocabulary bound)."""

_FULL_TOKEN = re.compile(r"TRAJ_([0-9]{4})")


def _check_vocab_size(vocab_size: int) -> int:
    if isinstance(vocab_size, bool) or not isinstance(vocab_size, (int, np.integer)):
        raise TypeError(f"vocab_size must be an int, got {vocab_size!r}")
    if not 1 <= int(vocab_size) <= MAX_VOCAB_SIZE:
        raise ValueError(f"vocab_size must be in [1, {MAX_VOCAB_SIZE}], got {vocab_size}")
    return int(vocab_size)


def token_string(token_id: int) -> str:
    """The string of one token id, e.g. ``7 -> "TRAJ_0007"``."""
    if isinstance(token_id, bool) or not isinstance(token_id, (int, np.integer)):
        raise TypeError(f"token id must be an int, got {token_id!r}")
    if not 0 <= int(token_id) < MAX_VOCAB_SIZE:
        raise ValueError(f"token id must be in [0, {MAX_VOCAB_SIZE}), got {token_id}")
    return f"{TOKEN_PREFIX}{int(token_id):0{TOKEN_DIGITS}d}"


def token_strings(vocab_size: int) -> list[str]:
    """All token strings of a vocabulary, in id order (what is added to the Qwen tokenizer)."""
    return [token_string(i) for i in range(_check_vocab_size(vocab_size))]


def format_tokens(ids: Iterable[int] | np.ndarray) -> str:
    """Space-separated token strings of a 1-D sequence of ids: ``[7, 2047] -> "TRAJ_0007 TRAJ_2047"``."""
    array = np.asarray(ids)
    if array.ndim != 1:
        raise ValueError(f"format_tokens expects a 1-D sequence of ids, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise TypeError(f"format_tokens expects integer ids, got dtype {array.dtype}")
    return " ".join(token_string(int(i)) for i in array)


def parse_tokens(text: str, vocab_size: int | None = None) -> list[int]:
    """Ids of every valid token occurrence in ``text``, in order.

    With ``vocab_size`` given, occurrences whose id is ``>= vocab_size`` are not valid tokens and
    are skipped; with ``None`` every 4-digit id counts.
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_tokens expects a str, got {type(text).__name__}")
    limit = MAX_VOCAB_SIZE if vocab_size is None else _check_vocab_size(vocab_size)
    ids = (int(match.group(1)) for match in TOKEN_PATTERN.finditer(text))
    return [i for i in ids if i < limit]


def is_token_string(piece: str, vocab_size: int) -> bool:
    """Whether ``piece`` is exactly one valid token string (``TRAJ_`` + 4 ASCII digits, id < vocab)."""
    limit = _check_vocab_size(vocab_size)
    if not isinstance(piece, str):
        return False
    match = _FULL_TOKEN.fullmatch(piece)
    return match is not None and int(match.group(1)) < limit


__all__ = [
    "MAX_VOCAB_SIZE",
    "TOKEN_PATTERN",
    "format_tokens",
    "is_token_string",
    "parse_tokens",
    "token_string",
    "token_strings",
]
