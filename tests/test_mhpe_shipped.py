"""The shipped MHPE model and what the main job does with it (issue: MHPE for real)."""

import json

import numpy as np
import pytest
import torch
from incli import call

from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS
from workbench.frontends.mhpe.loss import weight_loss, wta_loss
from workbench.frontends.mhpe.model import CheckpointError, MHPEConfig, MHPENet, export_weights, load_checkpoint, read_model_file, save_checkpoint

CLASSES = ["mug", "can", "box", "bowl", "clamp"]
HELD_OUT_SEED = 1001  # neither the training stream (7), its per-epoch held-out stream (1000) nor a run seed


def _crop_net(**kw):
    torch.manual_seed(0)
    return MHPENet(
        MHPEConfig(
            5,
            CLASSES,
            [0.7, 0.6, 1.3, 0.8, 1.1],
            trunk="resnet18",
            input="crop",
            crop_size=64,
            depth=True,
            allocentric=True,
            weight_branch=True,
            **kw,
        )
    )


def _crop_inputs():
    img = torch.rand(2, 3, 120, 160)
    depth = 3.0 + torch.rand(2, 120, 160)
    depth[1, :40] = 0.0  # no readings in a band: the median ignores them
    boxes = torch.tensor([[10, 20, 60, 70], [50, 30, 150, 110], [5, 5, 40, 50]], dtype=torch.float32)
    return img, boxes, torch.tensor([0, 0, 1]), torch.tensor([0, 2, 4]), torch.tensor([[150.0, 150.0, 80.0, 60.0]] * 3), depth


def test_weight_branch_sums_to_one_and_sends_no_gradient_to_the_pose_branches():
    net = _crop_net()
    q, t, logits, _ = net(*_crop_inputs())
    assert logits.shape == (3, 5)
    w = torch.softmax(logits, dim=1)
    assert torch.allclose(w.sum(dim=1), torch.ones(3), atol=1e-6)
    winner = torch.tensor([1, 3, 0])
    weight_loss(logits, winner).backward()
    for name, p in net.named_parameters():
        has = p.grad is not None and float(p.grad.abs().sum()) > 0
        assert has == name.startswith("weight."), name  # only the weight branch learns from it
    net.zero_grad()
    R = torch.eye(3).expand(3, 3, 3)
    loss, _, _ = wta_loss(q, t, R, torch.zeros(3, 3) + torch.tensor([0.0, 0.0, 3.0]), torch.randn(3, 20, 3))
    loss.backward()
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for n, p in net.named_parameters() if n.startswith("weight."))
    assert float(net.rot[-1].weight.grad.abs().sum()) > 0


def test_depth_prior_and_allocentric_rotation():
    net = _crop_net().eval()
    img, boxes, bidx, cls, K, depth = _crop_inputs()
    with torch.no_grad():
        q, t, _, _ = net(img, boxes, bidx, cls, K, depth)
        # translation starts at the prior: depth = median in the box (zeroed last layer); the
        # projected centre = the box centre
        rgb, d = net.crop(img, boxes, bidx, depth)
        z_box = net.box_depth(d)
    assert torch.allclose(t[:2, :, 2], z_box[:2, None].expand(2, 5), atol=1e-4)
    # the third box lies in the band without depth: the box-size prior f * diameter / size
    assert torch.isnan(z_box[2]) and torch.allclose(t[2, :, 2], torch.tensor(150.0 * 1.1 / 45.0), atol=1e-4)
    u = K[:, None, 0] * t[..., 0] / t[..., 2] + K[:, None, 2]
    assert torch.allclose(u, ((boxes[:, 0] + boxes[:, 2]) / 2)[:, None].expand(3, 5), atol=1e-3)
    assert torch.all(q[..., 0] >= 0) and torch.allclose(q.norm(dim=-1), torch.ones(3, 5), atol=1e-5)
    # allocentric: the same weights read as camera-frame rotations, turned by the rotation that
    # takes the optical axis onto the ray through the box centre (about an axis in the image plane)
    import dataclasses

    from workbench.frontends.mhpe.model import quat_to_rotmat

    ego = MHPENet(dataclasses.replace(net.config, allocentric=False)).eval()
    ego.load_state_dict(net.state_dict())
    with torch.no_grad():
        q_ego, t_ego, _, _ = ego(img, boxes, bidx, cls, K, depth)
    assert torch.allclose(t_ego, t)  # the translation does not depend on it
    turn = quat_to_rotmat(q).double() @ quat_to_rotmat(q_ego).double().transpose(-1, -2)  # (3, 5, 3, 3)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    ray = torch.stack([(centre[:, 0] - K[:, 2]) / K[:, 0], (centre[:, 1] - K[:, 3]) / K[:, 1], torch.ones(3)], dim=1).double()
    ray = ray / ray.norm(dim=1, keepdim=True)
    assert torch.allclose(turn[..., :, 2], ray[:, None, :].expand(3, 5, 3), atol=1e-5)  # optical axis -> the box's ray
    angle = torch.arccos(((turn.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert torch.allclose(angle, torch.arccos(ray[:, 2:]).expand(3, 5), atol=1e-4) and angle.min() > 0.1  # the shortest such turn, not nothing
    with pytest.raises(ValueError, match="RGB-D"):
        net(img, boxes, bidx, cls, K)


def test_malicious_pickle_checkpoint_is_refused_without_running_it(tmp_path, capsys):
    from workbench import process

    marker = tmp_path / "payload-ran"

    class Payload:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.ckpt"
    torch.save({"format": "workbench-mhpe-2", "model_config": {}, "model": Payload()}, path)
    with pytest.raises(CheckpointError, match="refused.*could run code") as exc:
        load_checkpoint(path)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    assert not marker.exists()
    capsys.readouterr()
    assert process.main(["synthetic", "--frames", "2", "--weights", str(path), "--out", str(tmp_path)]) == 2  # the command line refuses it too
    err = capsys.readouterr().err
    assert "refused" in err and "Traceback" not in err
    assert not marker.exists()


def test_exported_weights_are_small_fp16_and_load_weights_only(tmp_path):
    net = _crop_net()
    save_checkpoint(tmp_path / "a.ckpt", net)
    export_weights(tmp_path / "w.pt", net, {"note": "test"})
    assert (tmp_path / "w.pt").stat().st_size < 0.6 * (tmp_path / "a.ckpt").stat().st_size  # fp16: about half the fp32 checkpoint
    state = read_model_file(tmp_path / "w.pt")
    assert state["model"]["trunk.0.weight"].dtype == torch.float16 and state["provenance"] == {"note": "test"}
    m, _ = load_checkpoint(tmp_path / "w.pt")
    net.eval(), m.eval()
    x = _crop_inputs()
    with torch.no_grad():
        assert torch.allclose(net(*x)[1], m(*x)[1], rtol=2e-2, atol=2e-2)


def test_hypothesis_weight_of_zero_is_an_error_at_the_input(tmp_path, capsys):
    from workbench.core.records import PoseHypotheses
    from workbench.frontends.file import HypothesisFileError, read_hypotheses

    with pytest.raises(ValueError, match="mug: hypothesis weights must be 2 finite values > 0"):
        PoseHypotheses("mug", np.stack([np.eye(4)] * 2), np.array([1.0, 0.0]))
    import polars as pl

    rows = [
        {"frame": 3, "object": "mug", "hypothesis": j, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "tx": 0.0, "ty": 0.0, "tz": 3.0, "weight": w}
        for j, w in enumerate([0.5, 0.0])
    ]
    f = tmp_path / "h.csv"
    pl.DataFrame(rows).write_csv(f)
    with pytest.raises(HypothesisFileError, match=r"h.csv: row 2 \(frame 3, object 'mug', hypothesis 1\) has weight 0"):
        read_hypotheses(f)
    from workbench import process

    capsys.readouterr()
    assert process.main(["synthetic", "--frames", "4", "--frontend", "file", "--hypotheses", str(f), "--out", str(tmp_path), "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "weights must be > 0" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """`process synthetic` with no front-end options, a few frames."""
    out = tmp_path_factory.mktemp("default")
    from workbench import process

    p = call(process.main, "synthetic", "--frames", "12", "--out", out, "--name", "d")
    assert p.returncode == 0, p.stderr
    return out / "d", p.stdout


def test_process_synthetic_runs_the_shipped_mhpe_by_default(default_run):
    folder, stdout = default_run
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["frontend"] == "mhpe" and summary["weights"] == str(SHIPPED_WEIGHTS)
    assert summary["frontend_model"]["shipped"] and summary["frontend_model"]["hypothesis_weights"] == "learned"
    assert "front end: MHPE" in stdout and "shipped model" in stdout
    import polars as pl

    hyp = pl.read_parquet(folder / "hypotheses.parquet")
    w = hyp.group_by("frame", "object").agg(pl.col("weight").sum(), pl.col("weight").std().alias("sd"))
    assert np.allclose(w["weight"].to_numpy(), 1.0) and float(w["sd"].max()) > 0.01  # learned, not equal
    # the recording says which model made the hypotheses
    from rerun.chunk import RrdReader

    store = RrdReader(str(folder / "recording.rrd")).stream().collect()
    logs = pl.from_arrow(store.reader(index="log_time", contents="/log").to_arrow_table())
    text = logs[next(c for c in logs.columns if c.endswith("TextLog:text"))].to_list()
    assert any("front end MHPE resnet18 crop+depth N=5 (shipped model, sha256" in str(v) for v in text), text[:3]


def test_evaluate_on_the_builtin_scene_uses_the_scene_scaled_threshold(default_run, capsys):
    from workbench import evaluate

    folder, _ = default_run
    assert evaluate.main([str(folder)]) == 0
    assert "threshold 0.5 m" in capsys.readouterr().out
    ev = json.loads((folder / "evaluation.json").read_text())
    assert ev["threshold_m"] == 0.5
    assert evaluate.main([str(folder), "--threshold", "0.1"]) == 0 and json.loads((folder / "evaluation.json").read_text())["threshold_m"] == 0.1
    assert json.loads((folder / "evaluation.json").read_text())["add_auc"]["All"] < ev["add_auc"]["All"]


def test_equal_weights_switch(tmp_path):
    from workbench import process

    assert (
        process.main(
            ["synthetic", "--frames", "3", "--equal-weights", "--out", str(tmp_path), "--name", "e", "--backend", "averaging", "--no-record"]
        )
        == 0
    )
    import polars as pl

    hyp = pl.read_parquet(tmp_path / "e/hypotheses.parquet")
    assert np.allclose(hyp["weight"].to_numpy(), 0.2)
    assert json.loads((tmp_path / "e/summary.json").read_text())["frontend_model"]["hypothesis_weights"] == "equal"


def test_a_dataset_no_shipped_model_knows_defaults_to_the_simulator_and_says_why(tmp_path, ycbv_root, capsys):
    from workbench import process

    # the built-in scene with YCB-Video's meshes x5: neither shipped model knows those sizes
    capsys.readouterr()
    assert (
        process.main(
            [
                "synthetic",
                "--models",
                str(ycbv_root / "models"),
                "--frames",
                "2",
                "--out",
                str(tmp_path),
                "--name",
                "y",
                "--backend",
                "max-mixture",
                "--no-record",
                "--no-plots",
            ]
        )
        == 0
    )
    assert (
        "front end: the ambiguity simulator, since no shipped MHPE model knows the objects of the built-in scene with --models"
        in capsys.readouterr().out
    )
    assert json.loads((tmp_path / "y/summary.json").read_text())["frontend"] == "simulated"
    assert (
        process.main(
            [
                "synthetic",
                "--models",
                str(ycbv_root / "models"),
                "--frames",
                "2",
                "--frontend",
                "mhpe",
                "--out",
                str(tmp_path),
                "--name",
                "z",
                "--no-record",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "no shipped MHPE model knows this dataset's objects" in err and "Traceback" not in err


def test_shipped_weights_are_accurate_on_held_out_renders():
    """20 renders of scenes the model never saw: a real accuracy check of the shipped file."""
    from workbench.core.geometry import make_pose
    from workbench.core.metrics import add_error
    from workbench.frontends.mhpe.data import RandomScenes, frame_of_sample
    from workbench.frontends.mhpe.frontend import MHPEFrontend

    assert SHIPPED_WEIGHTS.stat().st_size <= 50 * 1024 * 1024
    state = read_model_file(SHIPPED_WEIGHTS)  # weights-only
    assert state["format"] == "workbench-mhpe-weights-2" and state["model_config"]["n_hypotheses"] == 5
    src = RandomScenes(HELD_OUT_SEED)
    fe = MHPEFrontend(SHIPPED_WEIGHTS, src.intrinsics)
    best = []
    for s in src.samples(20):
        frame = frame_of_sample(s)
        hyps = {h.object: h for h in fe(frame)}
        for i, name in enumerate(s.names):
            gt = make_pose(s.R[i], s.t[i])
            best.append(min(add_error(T, gt, src.models[name].points) for T in hyps[name].poses))
    med = float(np.median(best))
    assert len(best) >= 50 and med < MEDIAN_BEST_ADD_BOUND_M, med


MEDIAN_BEST_ADD_BOUND_M = 0.08  # measured 0.029 m on 438 held-out objects; untrained: ~0.4 m (objects 0.5-1.3 m across)
