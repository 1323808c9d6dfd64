"""NoRD's format reward r_f and length reward r_l (DESIGN.md, "Reward rules for malformed output").

- r_f = 0.25 iff the stripped text is non-empty and every whitespace-separated piece is one
  valid token string (``TRAJ_`` + 4 ASCII digits, id < vocabulary size); else 0.
- r_l = 0.25 iff the text holds exactly N valid token occurrences (N = 8 NAVSIM, 10 WaymoE2E).

Token syntax lives in :mod:`nord_verl.trajectory.tokens`; this module only applies the rules.
Nothing here raises on model output.
"""

from __future__ import annotations

from dataclasses import dataclass

from nord_verl.trajectory.tokens import is_token_string, parse_tokens

FORMAT_REWARD = 0.25  # r_f when the output is well formed (paper appendix, "Format Reward")
LENGTH_REWARD = 0.25  # r_l when the token count is right (paper appendix, "Length Reward")


@dataclass(frozen=True)
class ParsedOutput:
    """A response reduced to what the reward rules need."""

    token_ids: tuple[int, ...]  # every valid token occurrence, in order
    well_formed: bool  # the r_f condition

    def format_reward(self) -> float:
        return FORMAT_REWARD if self.well_formed else 0.0

    def length_reward(self, num_tokens: int) -> float:
        return LENGTH_REWARD if len(self.token_ids) == num_tokens else 0.0


def is_well_formed(text: str, vocab_size: int) -> bool:
    """The r_f condition: non-empty after stripping, and only valid token strings between whitespace."""
    pieces = text.split()
    return bool(pieces) and all(is_token_string(piece, vocab_size) for piece in pieces)


def parse_output(text: str, vocab_size: int) -> ParsedOutput:
    """Apply both rules to a decoded response."""
    if not isinstance(text, str):
        raise TypeError(f"the response must be a str, got {type(text).__name__}")
    return ParsedOutput(token_ids=tuple(parse_tokens(text, vocab_size)), well_formed=is_well_formed(text, vocab_size))


def format_reward(text: str, vocab_size: int) -> float:
    """r_f in {0, 0.25}."""
    return parse_output(text, vocab_size).format_reward()


def length_reward(text: str, num_tokens: int, vocab_size: int) -> float:
    """r_l in {0, 0.25}: exactly ``num_tokens`` valid token occurrences."""
    return parse_output(text, vocab_size).length_reward(num_tokens)
