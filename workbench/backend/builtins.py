"""The built-in back ends' names and registry entries, light: listing them (`--help`, the CLI's
choices) imports no gtsam; each `make` imports its solver when a run builds it. Every module
names a built-in back end by these constants, never by a literal."""

from __future__ import annotations

from workbench.backend import BACKENDS, BackendSpec
from workbench.backend.params import HybridParams, MaxMixtureParams
from workbench.core.registry import lazy

MAX_MIXTURE = "max-mixture"
AVERAGING = "averaging"
RANDOM = "random"
SINGLE = "single"
ORACLE = "oracle"
ODOMETRY = "odometry"
HYBRID = "hybrid"

_BUILTINS = (  # name, colour, help, options, needs truth, run by default (all but hybrid run on the run's iSAM2)
    (MAX_MIXTURE, (230, 60, 60), "One max-mixture factor over all N hypotheses (the paper's method).", MaxMixtureParams, False, True),
    (AVERAGING, (60, 130, 230), "A Gaussian factor on the mean hypothesis (chordal mean rotation, mean translation).", None, False, True),
    (RANDOM, (240, 170, 40), "A Gaussian factor on one hypothesis drawn uniformly (seeded).", None, False, True),
    (SINGLE, (150, 80, 200), "A Gaussian factor on the first branch.", None, False, True),
    (ORACLE, (60, 180, 90), "A Gaussian factor on the hypothesis closest to the ground truth (an upper bound).", None, True, True),
    (ODOMETRY, (120, 120, 120), "Odometry only, no object factors.", None, False, True),
    # hybrid costs ~2.6x max-mixture per frame (benchmarks/hybrid.py): run it with --backend hybrid
    (
        HYBRID,
        (230, 90, 190),
        "Max-mixture's components as the modes of a hybrid factor, solved by GTSAM's HybridSmoother.",
        HybridParams,
        False,
        False,
    ),
)

for _name, _color, _help, _options, _truth, _default in _BUILTINS:
    BACKENDS.register(
        _name,
        BackendSpec(
            lazy("workbench.backend.strategies", f"make_{_name.replace('-', '_')}"),
            _color,
            default=_default,
            help=_help,
            options=_options,
            needs_truth=_truth,
            on_isam2=_name != HYBRID,
        ),
    )
