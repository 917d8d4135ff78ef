"""Each back end's own settings, and the run's bundle of them (`BackendParams`).

Every default here was `SlamParams`' (the CLI's defaults are unchanged): the observation noise is
shared by every strategy, the rest belongs to one kind of back end.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from workbench.core.options import option, sigma_pair, switch

MAX_HYBRID_LEAVES = 1000
OBSERVATION_NOISE = ("learned", "fixed")
NULL_HELP = "max-mixture and hybrid: add a wide 'all hypotheses wrong' component"


@dataclass
class NoiseParams:
    """Observation and first-camera prior noise, the same for every back end."""

    # Observation covariance: rotation in radians; translation relative to the object's diameter
    # (scale-free: the same setting serves the x5 built-in scene and real YCB-Video objects).
    # The rotation sigma is deliberately looser than a good hypothesis's error: a camera metres
    # away turns a few degrees of object rotation into decimetres of camera position, so a tight
    # rotation term lets rotation noise drag the trajectory (tuned on seeds 10-11, not the
    # benchmark's seeds; see benchmarks/README.md).
    rotation_sigma: float = 0.2
    translation_sigma_rel: float = 0.03
    prior_sigma: float = 1e-4
    # Each hypothesis's own covariance where the front end gives one (an MHPE model with an
    # uncertainty branch, ICP's registration, a hypotheses file's columns); "fixed": the sigmas above
    # for every hypothesis, as before the models knew their uncertainty.
    observation_noise: str = option(
        "learned",
        "--observation-noise",
        choices=OBSERVATION_NOISE,
        help="learned (default): each hypothesis's own covariance where the front end gives one, else the fixed one; "
        "fixed: one covariance for every hypothesis (0.2 rad, 0.03 x the diameter)",
    )
    # A network's error on an object is much the same from much the same view: factors from frames
    # a camera barely moved between are one measurement counted many times, and they pull the
    # trajectory as if they agreed independently. With view_change_deg > 0 an object's observation
    # reaches the back ends only where the camera (by its odometry) turned, or moved as seen from the
    # object, by at least this angle since that object's last one (0: every frame, the paper's).
    view_change_deg: float = option(
        0.0,
        "--view-change",
        low=0.0,
        high=180.0,
        bounds_text="0 to 180 degrees",
        metavar="DEG",
        help="add an object's observation only where the camera's view of it changed by DEG since its last one "
        "(default 0: every frame); correlated errors of near-identical views then count once",
    )
    # The odometry's per-frame sigmas (rad, m), for every dataset format; None: the dataset's own
    # (its reader's measured or calibrated default, summary.json says which)
    odometry_sigmas: tuple[float, float] | None = option(
        None,
        "--odometry-sigmas",
        type=sigma_pair,
        metavar="RAD,M",
        help="the odometry's noise per frame the back ends assume, rotation (rad) and translation (m), "
        "for every dataset format; default: the dataset's own (summary.json odometry)",
    )

    def fixed_sigmas(self, diameter: float) -> tuple[float, ...]:
        """The fixed covariance's six sigmas for an object of this diameter: rotation rad x3, translation m x3."""
        return (self.rotation_sigma,) * 3 + (self.translation_sigma_rel * max(diameter, 1e-3),) * 3


# Past this many frames "auto" uses the fixed-lag smoother: full iSAM2 per frame at 3,000 frames
# costs 3-7x what it does at 300 here (benchmarks/long_runs.py), fixed-lag stays flat.
LONG_RUN_FRAMES = 1000


@dataclass
class Isam2Params:
    """The iSAM2 back end (`workbench.backend.slam`): every strategy but hybrid."""

    # Component switches reach iSAM2 only through relinearisation: relinearise every update
    # (skip 1) any variable that moved more than the threshold, so a changed argmax takes effect.
    relinearize_threshold: float = 0.05
    relinearize_skip: int = 1
    final_iterations: int = 3  # extra iSAM2 updates at the end for the final smoothed estimate
    switch_window: int = 30  # re-check this many earlier observations of each object seen, per frame
    # "isam2" (full smoothing, the paper's), "fixed-lag" (gtsam.IncrementalFixedLagSmoother over
    # the last `lag` seconds; landmarks are kept: bounded cost per frame) or "auto": a run picks by
    # its length (`for_length`); a back end built alone smooths fully
    smoother: str = option(
        "auto",
        "--smoother",
        choices=("auto", "isam2", "fixed-lag"),
        help=f"auto (default): isam2 for runs of up to {LONG_RUN_FRAMES:,} frames, fixed-lag beyond (full iSAM2's cost per frame grows "
        "with the map: every camera sees the same objects); isam2: full smoothing (the paper's); fixed-lag: bounded cost per frame",
    )
    lag: float = option(
        10.0,
        "--lag",
        low=1e-9,
        bounds_text="the fixed-lag window must be > 0 seconds",
        help="the fixed-lag window (--smoother fixed-lag, or auto on a long run), seconds (default 10)",
    )
    keyframe_every: int = option(
        1,
        "--keyframe-every",
        low=1,
        bounds_text="1 or more",
        metavar="K",
        help="object observations from every K-th frame only (default 1: every frame)",
    )

    def for_length(self, frames: int) -> tuple[Isam2Params, str | None]:
        """The settings a run of this many frames uses: "auto" made isam2 or fixed-lag; and why, where auto chose."""
        if self.smoother != "auto":
            return self, None
        long = frames > LONG_RUN_FRAMES
        why = f"auto: {frames:,} frames {'>' if long else '<='} {LONG_RUN_FRAMES:,}"
        return dataclasses.replace(self, smoother="fixed-lag" if long else "isam2"), why


@dataclass
class HybridParams:
    """The hybrid back end (`workbench.backend.hybrid`, where its approximations are described)."""

    leaves: int = option(
        5,
        "--hybrid-leaves",
        low=1,
        high=MAX_HYBRID_LEAVES,
        bounds_text=f"1 to {MAX_HYBRID_LEAVES} (each update's cost grows with it)",
        help="hybrid: joint mode assignments kept after each update (default 5)",
    )
    window: int = option(
        3,
        "--hybrid-window",
        low=0,
        high=1000,
        metavar="K",
        bounds_text="0 (commit every frame's modes at once) to 1000",
        help="hybrid: an observation's mode stays open (revisited at every rebuild) until it is K frames old (default 3)",
    )
    reopen_gate: float = option(
        22.46,
        "--hybrid-reopen-gate",
        low=0.0,
        metavar="D2",
        bounds_text="a squared Mahalanobis distance >= 0 (0: never re-open)",
        help="hybrid: a committed mode whose squared Mahalanobis distance to the estimate exceeds D2 is re-opened "
        "(default 22.46: chi-square, 6 dof, 0.999)",
    )
    init_views: int = 5  # views of a new landmark added together; 5 vs 3 vs 8 tuned on seeds 10-11 (benchmarks/README.md)
    fix_threshold: float = 0.99  # marginal above which a mode is fixed
    relinearize_every: int = 5  # frames between rebuilds at the current estimate (each revisits the open modes)
    final_iterations: int = 3  # rebuilds at the end for the final estimate
    switch_window: int = 30  # re-check this many earlier observations of each object seen, per frame
    null_hypothesis: bool = switch("--null-hypothesis", help=NULL_HELP)
    null_weight: float = 0.005  # the null component's (workbench.backend.maxmix.NullHypothesis)
    null_sigma_scale: float = 30.0


@dataclass
class MaxMixtureParams:
    """The max-mixture back end's own options (the rest is Isam2Params')."""

    null_hypothesis: bool = switch("--null-hypothesis", help=NULL_HELP)
    null_weight: float = 0.005  # the null component's weight and width (workbench.backend.maxmix.NullHypothesis)
    null_sigma_scale: float = 30.0
    # How the choice reaches iSAM2 (workbench.backend.maxmix): "auto" is custom on full iSAM2 (the
    # reference, cheaper there per frame on short runs) and swap on the fixed-lag smoother, where the
    # Python factor is relinearised every few frames (45 against 12.6 ms a frame: benchmarks/README.md)
    factor: str = option(
        "auto",
        "--max-mixture-factor",
        choices=("auto", "swap", "custom"),
        help="swap: the active component as a C++ between-factor, swapped when a re-check at the estimate finds another ahead; "
        "custom: a Python factor that re-selects whenever iSAM2 relinearises it (the reference); auto (default): custom on full iSAM2, "
        "swap on the fixed-lag smoother",
    )

    def factor_for(self, smoother: str) -> str:
        """The factor used on this smoother ("auto" resolved)."""
        return self.factor if self.factor != "auto" else ("swap" if smoother == "fixed-lag" else "custom")


@dataclass
class BackendParams:
    """A run's settings for every back end: each one reads its own part."""

    noise: NoiseParams = field(default_factory=NoiseParams)
    isam2: Isam2Params = field(default_factory=Isam2Params)
    hybrid: HybridParams = field(default_factory=HybridParams)
