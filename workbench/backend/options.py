"""The built-in back ends' own options (light: no gtsam, so a run spec and --help need none)."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.options import option, switch

MAX_HYBRID_LEAVES = 1000

NULL_HELP = "max-mixture and hybrid: add a wide 'all hypotheses wrong' component"


@dataclass
class MaxMixtureOptions:
    null_hypothesis: bool = switch("--null-hypothesis", help=NULL_HELP)


@dataclass
class HybridOptions:
    null_hypothesis: bool = switch("--null-hypothesis", help=NULL_HELP)
    leaves: int = option(5, "--hybrid-leaves", low=1, high=MAX_HYBRID_LEAVES,
                         bounds_text=f"1 to {MAX_HYBRID_LEAVES} (each update's cost grows with it)",
                         help="hybrid: joint mode assignments kept after each update (default 5)")
