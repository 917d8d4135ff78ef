"""The run spec and the command line built from the plug-ins' declared options: checked in one place,
before any work (unit tests: no run, no subprocess)."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from workbench.backend.params import HybridParams, Isam2Params, MaxMixtureParams
from workbench.core.errors import WorkbenchError
from workbench.core.options import SpecError, option
from workbench.core.records import CameraIntrinsics, ObjectModel, PoseHypotheses
from workbench.datasets import BopOptions, DatasetOptions, SyntheticOptions, YcbvOptions
from workbench.frontends.builtins import BopResultsOptions, FileOptions
from workbench.frontends.mhpe.options import (
    SHIPPED_WEIGHTS,
    SHIPPED_YCBV_WEIGHTS,
    MhpeOptions,
)
from workbench.frontends.simulated import SimulatorConfig
from workbench.run.cli import build_parser, spec_from_args
from workbench.run.pipeline import run
from workbench.run.screening import screen_hypotheses
from workbench.run.spec import DatasetSpec, OutputSpec, RunSpec, resolve, validate

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _spec(*argv: str) -> RunSpec:
    return spec_from_args(build_parser().parse_args(["synthetic", *argv]))


def test_each_plugin_gets_its_own_options_from_one_command_line():
    s = _spec(
        "--frontend",
        "simulated",
        "-n",
        "3",
        "--inclusion-rate",
        "0.5",
        "--backend",
        "max-mixture",
        "--backend",
        "hybrid",
        "--null-hypothesis",
        "--hybrid-leaves",
        "7",
        "--smoother",
        "isam2",
        "--keyframe-every",
        "2",
        "--seed",
        "4",
    )
    assert s.frontend == "simulated" and s.frontend_options == SimulatorConfig(n=3, inclusion_rate=0.5)
    assert s.backend_options == {"max-mixture": MaxMixtureParams(null_hypothesis=True), "hybrid": HybridParams(leaves=7, null_hypothesis=True)}
    assert s.isam2 == Isam2Params(smoother="isam2", lag=10.0, keyframe_every=2) and s.seed == 4 and s.dataset.options.seed == 4
    # the same -n reaches whichever front end runs, with that front end's default where it is not given
    assert _spec("--frontend", "bop", "--hypotheses", "r.csv", "-n", "2").frontend_options == BopResultsOptions(Path("r.csv"), 2)
    assert _spec("--frontend", "bop", "--hypotheses", "r.csv").frontend_options.n == 5
    assert _spec("--weights", "w.pt").frontend_options == MhpeOptions(Path("w.pt"))  # --weights means mhpe
    assert _spec("--hypotheses", "h.parquet").frontend == "file" and _spec("--hypotheses", "h.parquet").frontend_options == FileOptions(
        Path("h.parquet")
    )
    s = _spec("--no-images", "--frames", "12", "--no-record", "--out", "o", "--name", "n")
    assert s.dataset.options.images is False and s.dataset.options.frames == 12 and s.output == OutputSpec(Path("o"), "n", record=False)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--weights", "w.pt", "--frontend", "simulated"], "--weights is for --frontend mhpe, not --frontend simulated"),
        (
            ["--frontend", "file", "--hypotheses", "h.csv", "--inclusion-rate", "0.5"],
            "--inclusion-rate is for --frontend simulated, not --frontend file",
        ),
        (["--frontend", "simulated", "--hybrid-leaves", "3"], "--hybrid-leaves is for --backend hybrid, not the back ends: max-mixture"),
        (["--stdout"], "--stdout is not supported"),
        (["--video", "0050"], "--video is for --format ycbv, not this dataset, of format synthetic"),
        (["--trajectory", "t.txt"], "--trajectory is for --format ycbv or --format bop, not this dataset, of format synthetic"),
    ],
)
def test_options_of_plugins_that_do_not_run_are_refused(argv, message):
    with pytest.raises(SpecError, match=message):
        _spec(*argv)


@pytest.mark.parametrize(
    "spec, message",
    [
        (RunSpec(frontend="simulated", frontend_options=SimulatorConfig(n=0)), "-n 0: the number of hypotheses per object must be 1 to 64"),
        (RunSpec(frontend="simulated", frontend_options=SimulatorConfig(inclusion_rate=1.5)), "--inclusion-rate 1.5: a probability, 0 to 1"),
        (RunSpec(frontend="mhpe", frontend_options=MhpeOptions(engine="fast")), "--mhpe-engine fast: choose from auto, eager-fp32"),
        (RunSpec(frontend="simulated", isam2=Isam2Params(lag=0.0)), "--lag 0.0: the fixed-lag window must be > 0 seconds"),
        (RunSpec(frontend="simulated", isam2=Isam2Params(keyframe_every=0)), "--keyframe-every 0: 1 or more"),
        (RunSpec(frontend="simulated", backends=("hybrid",), isam2=Isam2Params(smoother="fixed-lag")), "back end hybrid has its own smoother"),
        (RunSpec(frontend="simulated", backends=("hybrid",), backend_options={"hybrid": HybridParams(leaves=0)}), "--hybrid-leaves 0: 1 to 1000"),
        (RunSpec(frontend="simulated", backend_options={"hybrid": HybridParams()}), "options for back ends that do not run: hybrid"),
        (RunSpec(DatasetSpec(options=DatasetOptions(frames=1)), frontend="simulated"), "--frames 1: a run needs at least 2 frames"),
        (RunSpec(frontend="simulated", frontend_options=MhpeOptions()), "front end simulated: options must be a SimulatorConfig, not MhpeOptions"),
        (RunSpec(frontend="nope"), "unknown front end 'nope'; known: mhpe, simulated"),
        (
            RunSpec(DatasetSpec(format_options=YcbvOptions(video="0050")), frontend="simulated"),
            "dataset format synthetic: its options are SyntheticOptions, not a YcbvOptions",
        ),
    ],
)
def test_validate_says_what_is_wrong_before_any_work(spec, message, tmp_path):
    with pytest.raises(WorkbenchError, match=message):  # SpecError; an unknown name: the registry's UnknownName
        validate(resolve(spec))
    out = RunSpec(
        spec.dataset, spec.frontend, spec.frontend_options, spec.backends, spec.backend_options, spec.isam2, output=OutputSpec(tmp_path, "r")
    )
    with pytest.raises(WorkbenchError, match=message):  # run() refuses it the same way, and writes nothing
        run(out)
    assert not any(tmp_path.iterdir())


def test_the_default_front_end_is_mhpe_where_a_shipped_model_knows_the_objects():
    assert _spec("-n", "4").frontend_options == MhpeOptions(SHIPPED_WEIGHTS, n=4)  # the default front end gets its flags too
    with pytest.raises(SpecError, match="--inclusion-rate is for --frontend simulated, not --frontend mhpe"):
        _spec("--inclusion-rate", "0.5")
    s = resolve(RunSpec())
    assert s.frontend == "mhpe" and s.frontend_options.weights == SHIPPED_WEIGHTS and s.note is None
    s = resolve(RunSpec(DatasetSpec(format_options=SyntheticOptions(models=SHARED / "ycbv" / "models"))))
    assert s.frontend == "simulated" and "no shipped MHPE model knows the objects of the built-in scene with --models" in s.note
    s = resolve(RunSpec(frontend="mhpe", frontend_options=MhpeOptions(equal_weights=True)))
    assert s.frontend_options == MhpeOptions(SHIPPED_WEIGHTS, equal_weights=True)  # the shipped model, the user's other options kept
    if not (SHARED / "ycbv").is_dir():
        pytest.skip(f"{SHARED / 'ycbv'} is absent: the YCB-Video default is not checked")
    s = resolve(RunSpec(DatasetSpec(str(SHARED / "ycbv"))))
    assert s.frontend == "mhpe" and s.frontend_options.weights == SHIPPED_YCBV_WEIGHTS


def test_screen_hypotheses_drops_and_counts_what_no_camera_could_see():
    K = CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    model = ObjectModel("box", np.zeros((8, 3)), diameter=0.2)

    def pose(t):
        T = np.eye(4)
        T[:3, 3] = t
        return T

    poses = np.stack([pose([0, 0, 1.0]), pose([0, 0, -1.0]), pose([0, 0, 0.01]), pose([50.0, 0, 1.0]), pose([0, 0, 500.0])])
    dropped = {"behind_camera": 0, "outside_image": 0, "too_far": 0}
    kept = screen_hypotheses([PoseHypotheses("box", poses, np.array([0.4, 0.1, 0.1, 0.2, 0.2]))], K, {"box": model}, dropped)
    assert dropped == {"behind_camera": 2, "outside_image": 1, "too_far": 1}
    assert len(kept) == 1 and len(kept[0].poses) == 1 and np.allclose(kept[0].poses[0], poses[0])
    assert kept[0].weights[0] == pytest.approx(1.0)  # the survivor's weight, renormalised
    dropped = dict.fromkeys(dropped, 0)
    assert screen_hypotheses([PoseHypotheses("box", poses[1:3])], K, {"box": model}, dropped) == []  # all dropped: no observation


def test_a_run_without_outputs_writes_no_folder(tmp_path, monkeypatch):
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    monkeypatch.chdir(tmp_path)
    ds = SyntheticDataset(SyntheticConfig(frames=15, seed=2, render=False))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture", "odometry"), seed=2, output=OutputSpec.none()))
    assert res.folder is None and not any(tmp_path.iterdir())
    m = res.summary.backends
    assert res.summary.frames == 15 and m["max-mixture"].ape_translation_rmse_m < m["odometry"].ape_translation_rmse_m
    assert res.backends["max-mixture"].cameras().shape == (15, 4, 4)


def test_the_docs_python_example_runs_as_written(tmp_path, monkeypatch):
    text = (Path(__file__).resolve().parents[1] / "docs" / "python.md").read_text()
    block = text.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(block, "docs/python.md", "exec"), scope)
    res = scope["result"]
    assert res.folder is None and res.summary.frames == 100 and set(res.summary.backends) == {"max-mixture", "averaging"}
    assert res.summary.backends["max-mixture"].ape_translation_rmse_m < 0.2 and not any(tmp_path.iterdir())


def test_each_dataset_format_gets_its_own_options(tmp_path):
    s = _spec("--models", "m", "--frames", "9")
    assert s.dataset.format_options == SyntheticOptions(models=Path("m")) and s.dataset.options == DatasetOptions(frames=9)
    root = tmp_path / "bop"  # a BOP root as detect sees it: models/ and a scene folder with its cameras
    (root / "test" / "000001").mkdir(parents=True)
    (root / "models").mkdir()
    (root / "test" / "000001" / "scene_camera.json").write_text("{}")
    s = spec_from_args(build_parser().parse_args([str(root), "--scene", "1", "--split", "test", "--odometry", "o.txt"]))
    assert s.dataset.format == "bop" and s.dataset.format_options == BopOptions(odometry=Path("o.txt"), scene=1)
    with pytest.raises(SpecError, match="--video is for --format ycbv, not this dataset, of format bop"):
        spec_from_args(build_parser().parse_args([str(root), "--video", "0001"]))


@dataclass
class _SeveralValues:
    size: tuple[int, int] | None = option(None, "--size", nargs=2, help="width height")
    point: tuple[float, float, float] = option((0.0, 0.0, 0.0), "--point", nargs=3, metavar=("X", "Y", "Z"))


def test_a_flag_of_several_values_fills_one_tuple_field(capsys):
    import argparse

    from workbench.run.cli import _add_fields, options_from

    p = argparse.ArgumentParser()
    _add_fields(p, _SeveralValues, {})
    assert options_from(_SeveralValues, p.parse_args(["--size", "640", "480", "--point", "1", "2.5", "-3"])) == _SeveralValues(
        (640, 480), (1.0, 2.5, -3.0)
    )
    assert options_from(_SeveralValues, p.parse_args([])) == _SeveralValues()  # the declared defaults
    assert "--point X Y Z" in p.format_help()
    with pytest.raises(SystemExit):
        p.parse_args(["--size", "640"])  # argparse: expected 2 arguments
    assert "expected 2 arguments" in capsys.readouterr().err


def test_icp_declares_its_flags_like_every_other_option_set():
    """ICP's four settings are flags of their own (they could not be set from the command line),
    checked like the rest, and refused without --icp."""
    from workbench.core.options import SpecError
    from workbench.run.cli import build_parser, spec_from_args
    from workbench.run.refine import IcpParams
    from workbench.run.spec import validate

    parse = lambda *a: spec_from_args(build_parser().parse_args(["synthetic", *a]))  # noqa: E731
    assert parse().icp is None and parse("--icp").icp == IcpParams()
    spec = parse("--icp", "--icp-iterations", "5", "--icp-max-distance", "0.05", "--icp-points", "500", "--icp-min-points", "20")
    assert spec.icp == IcpParams(max_distance_rel=0.05, max_iterations=5, max_points=500, min_points=20)
    with pytest.raises(SpecError, match="--icp-iterations sets ICP, which runs with --icp only"):
        parse("--icp-iterations", "5")
    with pytest.raises(SpecError, match="--icp-max-distance 0"):
        validate(parse("--icp", "--icp-max-distance", "0"))


@pytest.mark.parametrize("which", ["synthetic", "ycbv"])
def test_a_run_recognises_its_dataset_once(which, monkeypatch, tmp_path):
    """From the command line to the last output, the dataset's format is recognised once
    (workbench.run.spec.resolve): every format's `detect` is counted."""
    import dataclasses

    from incli import call

    from workbench import process
    from workbench.datasets import DATASETS

    if which == "ycbv" and not (SHARED / "ycbv").is_dir():
        pytest.skip(f"{SHARED / 'ycbv'} is absent")
    asked = []
    for name, fmt in DATASETS.items():

        def counted(source, _name=name, _detect=fmt.detect):
            asked.append(_name)
            return _detect(source)

        monkeypatch.setitem(DATASETS._entries, name, dataclasses.replace(fmt, detect=counted))
    source = "synthetic" if which == "synthetic" else str(SHARED / "ycbv")
    where = [] if which == "synthetic" else ["--video", "0050"]
    p = call(process.main, source, *where, "--frames", "3", "--frontend", "simulated", "--backend", "max-mixture", "--no-record", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    detections = asked.count(next(iter(asked)))  # detect is asked of each format in turn until one says yes: one round
    assert asked[-1] == which and len(asked) == list(DATASETS.names()).index(which) + 1 and detections == 1, asked
