"""Variety: how far two seeds' motions differ (`--variety` of synth, live and eval).

eta, the variational noise (model/streaming.py, Decision 9), is drawn as
    eta = mu + variety * sigma * n,    n ~ N(0, I) from the seeded generator,
where mu, sigma are the learned prior's. variety 1 is the prior as trained; 0 is its mean, so every
seed gives the same motion; in between, the same seed keeps its direction and shrinks toward the
mean. What it trades (gesture semantics and per-clip FGD against the seeds' difference and the
pooled FGD) is measured in docs/RESULTS.md, "Variety". No torch here: the CLIs import it for --help.
"""
from __future__ import annotations

from bodyformer.model.errors import UserError

DEFAULT_VARIETY = 1.0
MAX_VARIETY = 2.0        # beyond twice the prior's spread the decoder sees etas it never met


def check_variety(variety: float) -> float:
    """The --variety of every command, or a one-sentence UserError."""
    if not 0.0 <= float(variety) <= MAX_VARIETY:
        raise UserError(f"--variety must be between 0 (every seed alike) and {MAX_VARIETY:g} "
                        f"(default {DEFAULT_VARIETY:g}); got {variety:g}")
    return float(variety)


def add_variety_argument(parser) -> None:
    parser.add_argument("--variety", type=float, default=DEFAULT_VARIETY,
                        help=f"how far seeds differ: the spread of the variational noise eta around "
                             f"its mean, 0 (one motion for every seed) to {MAX_VARIETY:g} "
                             f"(default {DEFAULT_VARIETY:g})")
