"""The recording's colours, error series and default blueprint (the viewer's layout)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from workbench.core import entities as E
from workbench.core.records import FrameErrors

APP_ID = "workbench"
ACTIVE = (40, 220, 60)
INACTIVE = (150, 150, 150)
BEFORE_ICP = (250, 160, 40)


@dataclass(frozen=True)
class ErrorSeries:
    """One per-frame error plot: `key` is both the `FrameErrors` field it reads and its entity (errors/<key>/<backend>)."""

    key: str
    title: str

    def value(self, errors: FrameErrors) -> float | None:
        return getattr(errors, self.key)


ERROR_SERIES = (  # in plot order
    ErrorSeries("camera_translation_m", "Camera translation error (m)"),
    ErrorSeries("camera_rotation_deg", "Camera rotation error (°)"),
    ErrorSeries("landmark_m", "Landmark translation error (m)"),
)

log = logging.getLogger("workbench.recording")


def blueprint(
    backends: tuple[str, ...] = (),
    focus: str | None = None,
    objects: list | None = None,
    absent: dict[str, str] | None = None,
    failures: bool = False,
    eye=None,
):
    """The default layout, built for "where did ambiguity break the run?": the 3D view shows the
    objects, hypotheses and trajectories of the back end in focus (the others and the depth cloud
    are in the tree, hidden: one click shows them), the image with the hypotheses projected, the
    errors one quantity per plot, the focus back end's active branch per object as points, the
    log, on the `frame` timeline, paused. objects: world positions of the objects (ground-truth
    landmarks), where the 3D eye looks. absent: error series (ERROR_SERIES keys) without ground
    truth -> why: a text panel in place of the plot says it. failures: a plot of the failures per
    frame of each kind (workbench.recording.marks) under the active branch. eye: the 3D view's eye
    (rrb.EyeControls3D) in place of the one aimed at `objects`."""
    import rerun.blueprint as rrb

    hidden = {E.DEPTH: rrb.EntityBehavior(visible=False)}
    hidden |= {E.root(b): rrb.EntityBehavior(visible=False) for b in backends if b != focus}
    if eye is None and objects:
        c = np.mean(objects, axis=0)
        d = max(2.5 * float(np.max(np.linalg.norm(np.asarray(objects) - c, axis=1))), 1.0)
        eye = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, position=(c + np.array([d, -d, 0.8 * d])).tolist(), look_target=c.tolist(), eye_up=[0.0, 0.0, 1.0]
        )
    absent = absent or {}
    plots = [
        rrb.TextDocumentView(name=f"{series.title}: no ground truth", origin=E.errors(series.key))
        if series.key in absent
        else rrb.TimeSeriesView(name=series.title, origin=E.errors(series.key))
        for series in ERROR_SERIES
    ]
    # The error plots side by side under the 3D view, tall enough that each legend names all of
    # its series (six back ends by default; stacked in the right column they had room for three).
    left = rrb.Vertical(
        rrb.Spatial3DView(name=f"3D: objects, hypotheses, {focus or 'estimates'}", origin=E.WORLD, overrides=hidden, eye_controls=eye),
        rrb.Horizontal(*plots),
        row_shares=[3, 2],
    )
    right = [rrb.Spatial2DView(name="Image + hypotheses", origin=E.IMAGE)]
    shares = [2.7]
    if focus is not None:  # room for a YCB-Video scene's objects in its legend
        right.append(rrb.TimeSeriesView(name=f"Active branch per object ({focus})", origin=E.active(focus)))
        shares.append(2.3)
    if failures:  # room for the eight kinds in its legend
        right.append(rrb.TimeSeriesView(name=f"Failures per frame ({focus})", origin=E.FAILURES))
        shares.append(3.0)
    right.append(rrb.TextLogView(name="Log", origin=E.LOG))
    shares.append(1.3)
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame", play_state="paused", state="collapsed"),
        collapse_panels=True,
    )


def recording_eye(reader):
    """The 3D eye of a recording's own blueprint (reader: its rerun.chunk.RrdReader) (workbench.recording.blueprint aims it at the objects), or None."""
    import rerun.blueprint as rrb

    try:
        stores = reader.blueprints()
        if not stores:
            return None
        found = {}
        for chunk in reader.store(store=stores[-1]).stream().filter(content="/view/**").to_chunks():
            batch = chunk.to_record_batch()
            for name in ("position", "look_target", "eye_up"):
                col = f"EyeControls3D:{name}"
                if col in batch.schema.names and batch.num_rows:
                    found[name] = batch.column(col).to_pylist()[-1][0]
        if "position" not in found or "look_target" not in found:
            return None
        return rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, position=found["position"], look_target=found["look_target"], eye_up=found.get("eye_up", [0.0, 0.0, 1.0])
        )
    except (OSError, ValueError, RuntimeError, KeyError, IndexError, TypeError):
        return None  # only the view's starting eye: the viewer frames the scene itself
