"""The recording's entity paths (workbench.recording writes them; tests and notebooks read them). No imports.

Entity tree:
  world/ground_truth/camera                    ground-truth camera pose
  world/ground_truth/camera/image              pinhole; rgb (JPEG), boxes (class labels)
  world/ground_truth/camera/depth              half-resolution pinhole; depth (16-bit PNG, mm)
  world/ground_truth/camera/image/hypotheses/<backend>/<obj>   hypotheses projected on the image, coloured by status
  world/ground_truth/objects/<obj>             ground-truth object poses and model points
  world/ground_truth/trajectory                ground-truth camera path
  world/odometry_input/trajectory              the odometry given to the back ends, anchored at the first camera
  world/ground_truth/camera/hypotheses_frontend/<obj>/<j>   with --icp: the front end's hypotheses before ICP, placed by the ground-truth camera
  world/<backend>/camera                       the back end's online camera estimate after each update
  world/<backend>/camera/hypotheses/<obj>/<j>  hypotheses placed by that estimate; colour = status, label = branch
  world/<backend>/landmarks/<obj>              online landmark estimates; final/ the smoothed result at the end
  world/<backend>/trajectory                   the whole optimised trajectory (every few frames and at the end)
  active/<backend>/<obj>                       active component (branch index) of each new observation, as points
  errors/{camera_translation_m,camera_rotation_deg,landmark_m}/<backend>   per-frame errors against ground truth
  log                                          text log: skipped frames, warnings, component switches
  log/failures/<kind>/<obj>                    one entry per failure (workbench.analysis.failures), at its frame: kind, object, branches
  failures/<kind>                              per-frame count of the focus back end's failures of each kind

The comparison recording (compare.rrd, workbench.recording.comparison) holds each run's tree under its own root:
  run/<label>/<any path above>                 that run's entities, on the shared `frame` timeline

A `<name>` under world/ is a back end or one of the trajectories GROUND_TRUTH and ODOMETRY_INPUT.
Readers (rerun's dataframe API) spell an entity with a leading "/": `query` does.
"""

from __future__ import annotations

WORLD = "world"
LOG = "log"
GROUND_TRUTH = "ground_truth"  # also the name of its trajectory and colour
ODOMETRY_INPUT = "odometry_input"
RUN = "run"  # the comparison recording's parent of the runs' roots


def root(name: str) -> str:
    """A back end's (or the ground truth's) subtree of the 3D world."""
    return f"{WORLD}/{name}"


def camera(name: str) -> str:
    return f"{root(name)}/camera"


GT_CAMERA = camera(GROUND_TRUTH)
IMAGE = f"{GT_CAMERA}/image"
IMAGE_RGB = f"{IMAGE}/rgb"
IMAGE_BOXES = f"{IMAGE}/boxes"
DEPTH = f"{GT_CAMERA}/depth"
DEPTH_IMAGE = f"{DEPTH}/depth"
FRONTEND_HYPOTHESES = f"{GT_CAMERA}/hypotheses_frontend"  # with --icp


def points(entity: str) -> str:
    """The model points drawn under an object's (or hypothesis's) pose entity."""
    return f"{entity}/points"


def gt_object(obj: str) -> str:
    return f"{root(GROUND_TRUTH)}/objects/{obj}"


def trajectory(name: str) -> str:
    return f"{root(name)}/trajectory"


def uncertainty(entity: str) -> str:
    """The 1-sigma ellipsoid of a hypothesis's position, drawn under its pose entity."""
    return f"{entity}/uncertainty"


def hypotheses(backend: str) -> str:
    """Parent of `<obj>/<j>`: the hypotheses placed by the back end's camera estimate."""
    return f"{camera(backend)}/hypotheses"


def image_hypotheses(backend: str) -> str:
    """Parent of `<obj>`: the hypotheses projected onto the image, coloured by the back end's choice."""
    return f"{IMAGE}/hypotheses/{backend}"


def landmark(backend: str, obj: str) -> str:
    return f"{root(backend)}/landmarks/{obj}"


def final_landmark(backend: str, obj: str) -> str:
    return f"{root(backend)}/final/landmarks/{obj}"


def active(backend: str, obj: str | None = None) -> str:
    return f"active/{backend}" if obj is None else f"active/{backend}/{obj}"


FAILURES = "failures"
FAILURE_LOG = f"{LOG}/failures"


def failure_log(kind: str, obj: str) -> str:
    return f"{FAILURE_LOG}/{kind}/{obj}"


def failures(kind: str) -> str:
    """kind: a failure kind or switch class (workbench.analysis.failures)."""
    return f"{FAILURES}/{kind}"


def errors(key: str, backend: str | None = None) -> str:
    """key: an error series (workbench.recording.ERROR_SERIES)."""
    return f"errors/{key}" if backend is None else f"errors/{key}/{backend}"


def bad_run_label(label: str) -> str | None:
    """Why `label` cannot name a run's root run/<label> (None: it can): one path part of letters,
    digits, '_', '-' and '.'."""
    import re

    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", label) or label in (".", ".."):
        return "use letters, digits, '_', '-' and '.' only; it names the run's root run/<label>"
    return None


def run_root(label: str) -> str:
    """A run's root in the comparison recording; label: one plain path part (no "/")."""
    return f"{RUN}/{label}"


def in_run(label: str, entity: str) -> str:
    """An entity of a run's own recording, as the comparison recording places it."""
    return f"{run_root(label)}/{entity}"


def query(entity: str, subtree: bool = False) -> str:
    """The entity as rerun's dataframe API names it ("/world/..."); subtree: it and everything below."""
    return f"/{entity}/**" if subtree else f"/{entity}"
