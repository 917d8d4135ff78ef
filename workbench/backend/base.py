"""The back-end interface: what a run needs of a back end (`Backend`), what a strategy turns an
observation into (`Strategy`, `Observation`), and the plain records a back end reports
(`ObservationRecord`, `FinalChoice`).

Implementations: `workbench.backend.slam.Isam2Slam` (iSAM2 / fixed-lag, every strategy but hybrid)
and `workbench.backend.hybrid.HybridSlam`, siblings on `workbench.backend.common.SlamBase`. An
extension may implement `Backend` from scratch: the pipeline, the recorder and the tables use
nothing else.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import gtsam
    import numpy as np

    from workbench.backend.archive import ObservationArchive
    from workbench.backend.maxmix import MaxMixture
    from workbench.core.records import BackendStep, Frame, PoseHypotheses, SwitchEvent


@dataclass
class Observation:
    """What a strategy made of one object's hypotheses in one frame."""

    factor: gtsam.NonlinearFactor | None  # None: the back end installs one component at a time (max-mixture's swap)
    mixture: MaxMixture  # the hypotheses as components (the factor itself for max-mixture)
    chosen: int | None = None  # the branch a single-hypothesis baseline used; None: all / a mean


@dataclass
class ObservationRecord:
    frame: int  # dataset frame index
    camera: int  # camera index in this back end (key X(camera))
    object: str
    mixture: MaxMixture  # its components: the N hypotheses (and the null component)
    chosen: int | None
    active_online: int | None = None  # active component right after this frame's update
    active_now: int | None = None  # at the latest re-check (switch detection)
    mode_key: int | None = None  # hybrid back end only: the observation's discrete key
    component: int | None = None  # swap: the component its factor holds now (None: the factor chooses its own)
    factor_index: int | None = None  # swap: that factor's index in the solver


@dataclass(frozen=True)
class FinalChoice:
    """One observation at the end of a run: its rows of choices.parquet, one per component."""

    frame: int
    object: str
    n_hypotheses: int
    null_index: int | None  # index of the null component, where the observation has one
    active_online: int | None  # component in use right after its frame's update (None: no choice, e.g. averaging)
    active_final: int | None  # at the final estimate
    mahalanobis: tuple[float, ...]  # to the final estimate, per component


class Strategy(Protocol):
    """Turns one observation (N hypotheses) into a factor and a landmark initial value."""

    name: str
    switches: bool  # whether its active component can change (max-mixture)

    def observation(self, key_camera: int, key_object: int, hyps: PoseHypotheses, frame: Frame) -> Observation | None: ...

    def initial_relative_pose(self, hyps: PoseHypotheses, frame: Frame) -> np.ndarray | None: ...


@runtime_checkable
class Backend(Protocol):
    """One back end in a run. Stepped once per frame, finished once; then its final estimate and
    what it reports are read. Nothing else of it is used by the pipeline, the recorder
    (`BackendStep`s) or the tables (`final_choices`)."""

    # Where it retires observations: the run folder's (BackendContext.archive, which its `make` sets);
    # the tables remove its files at the end. A back end that retires no observations leaves it empty.
    archive: ObservationArchive

    @property
    def name(self) -> str:
        """Its name in the registry, the tables, the summary and the recording."""
        ...

    @property
    def seconds(self) -> list[float]:
        """Time of each step's update (the summary's seconds_per_frame)."""
        ...

    @property
    def faults(self) -> list[str]:
        """Numerical problems met and recovered from (the summary's numerical_faults)."""
        ...

    def step(self, frame: Frame, hypotheses: list[PoseHypotheses], first_pose: np.ndarray | None = None) -> BackendStep:
        """Add one frame and update; its online estimates and choices (errors are the caller's)."""
        ...

    def finish(self) -> list[SwitchEvent] | None:
        """The final (smoothed) estimate, once, after the last step; the switches its final
        re-check made, where it revisits its choices at the end (None or []: none)."""
        ...

    def cameras(self) -> np.ndarray:
        """(frames, 4, 4) estimated T_wc, one per step."""
        ...

    def landmarks(self) -> dict[str, np.ndarray]:
        """Object name -> estimated T_wo."""
        ...

    def observations(self) -> Iterator[ObservationRecord]:
        """Every observation it added, in frame order (analysis; the tables use final_choices)."""
        ...

    def final_choices(self) -> Iterator[FinalChoice]:
        """Every observation at the final estimate, in the order of observations()."""
        ...
