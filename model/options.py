"""Range checks of command-line numbers that several subcommands share (no torch here: the CLIs
import it for --help).

Each `*_type(flag)` is an argparse ``type=``: text that is not a number at all stays argparse's
own error, a number out of range raises `UserError` while the arguments are parsed, so the CLI
prints one sentence and exits 2 before anything starts (docs/ARCHITECTURE.md, "Errors").
"""
from __future__ import annotations

import math

from bodyformer.model.errors import UserError

SEED_MAX = 2**64 - 1      # torch.Generator.manual_seed takes 0 ... 2^64 - 1; numpy's SeedSequence 0 and up


def check_seed(seed, flag: str = "--seed") -> int:
    """A seed every generator here takes (torch's and numpy's), or a one-sentence UserError."""
    seed = int(seed)
    if not 0 <= seed <= SEED_MAX:
        raise UserError(f"{flag} must be a whole number from 0 to {SEED_MAX} (2^64 - 1), got {seed}")
    return seed


def seed_type(flag: str = "--seed"):
    """argparse type of a seed option."""
    def seed(text: str) -> int:
        return check_seed(int(text), flag)
    return seed


def add_seed_argument(parser, default: int = 0, help: str | None = None, flag: str = "--seed") -> None:
    parser.add_argument(flag, type=seed_type(flag), default=default,
                        help=help or f"variation seed, 0 to 2^64 - 1 (default {default})")


def check_positive_seconds(value, flag: str) -> float:
    """A finite number of seconds above 0, or a one-sentence UserError (nan and inf included)."""
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"{flag} must be a positive number of seconds, got {value:g}")
    return value


def positive_seconds_type(flag: str):
    """argparse type of a duration option."""
    def seconds(text: str) -> float:
        return check_positive_seconds(float(text), flag)
    return seconds
