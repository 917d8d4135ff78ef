"""MHPE inference as a front end: all boxes of a frame in one forward pass; hypotheses in the
camera frame go to the back end unchanged, with the weight branch's softmax as their weights."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np

from workbench.core.geometry import make_pose, quat_to_matrix
from workbench.core.records import MIN_WEIGHT, CameraIntrinsics, Frame, PoseHypotheses
from workbench.frontends.mhpe.engine import (
    ENGINES,
    GRAPH_ENGINES,
    agrees,
    cpu_description,
    cpu_has_bf16,
    hypothesis_difference,
    tolerance,
)
from workbench.frontends.mhpe.options import SHIPPED_WEIGHTS, SHIPPED_YCBV_WEIGHTS, MhpeOptions

log = logging.getLogger("workbench.mhpe")


def file_digest(path: Path, full: bool = False) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest() if full else h.hexdigest()[:12]


class MHPEFrontend:
    """`engine`: "auto" (default), "eager-fp32", "eager-bf16", "onnxruntime", "openvino" or
    "openvino-bf16" (workbench.frontends.mhpe.engine says what each is and how "auto" picks one;
    `fast=False` is "eager-fp32"). A mode that cannot run here (its package not installed, the
    export failed, an image-input model) is left out with one warning (a forced one falls back to
    the fastest agreeing torch mode), and describe() says so. `cache`: where exported engine files go (default engine.cache_dir())."""

    name = "mhpe"

    def __init__(
        self,
        weights: Path,
        intrinsics: CameraIntrinsics,
        device: str | None = None,
        expect_n: int | None = None,
        fast: bool = True,
        equal_weights: bool = False,
        engine: str = "auto",
        cache: Path | None = None,
    ):
        import torch

        from workbench.frontends.mhpe.model import calibration_of, class_points_of, load_checkpoint

        if engine not in ENGINES:
            raise ValueError(f"unknown MHPE engine {engine!r}; choose from {', '.join(ENGINES)}")
        self.torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model, state = load_checkpoint(weights, self.device, expect_n)
        self.model.to(self.device).eval()
        self.classes = self.model.config.classes
        self.K = intrinsics
        self.weights = Path(weights)
        self.equal_weights = equal_weights or not self.model.config.weight_branch
        self.sha256 = file_digest(self.weights, full=True)
        self.digest = self.sha256[:12]
        self._warned: set[str] = set()
        self.class_points = class_points_of(state, self.model.config)  # the training meshes' points (newer files)
        self.offsets: dict[str, np.ndarray] = {}  # class -> T (trained frame <- dataset model frame), where they differ
        self.skipped_classes: dict[str, str] = {}  # class -> why its detections get no hypotheses
        self.calibration = calibration_of(state)  # how the weights combine with the depth check (None: older files)
        self.dataset_models: dict = {}  # class -> the dataset's ObjectModel (register_models)
        self.surfaces: dict = {}  # class -> its surface points and normals, the depth check's (register_models)
        self.depth_frames = [0, 0]  # frames with detections scored against their depth / without depth
        self.requested = engine if fast else "eager-fp32"
        self.cache = Path(cache) if cache is not None else None
        self.engine: str | None = None  # the mode in use, from the first frame with detections
        self.fallback: str | None = None  # why a requested or candidate mode is not used
        self.timings_ms: dict[str, float] = {}
        self.differences: dict[str, dict] = {}
        self.chosen_on: str | None = None
        self._models = {"eager-fp32": self.model}
        self._graph: dict = {}  # GRAPH_ENGINES mode -> its network over the exported file
        self._onnx: dict | None = None
        if self.device != "cpu":
            self.engine = "eager-fp32" if self.requested == "auto" or self.requested in GRAPH_ENGINES else self.requested
            if self.requested in GRAPH_ENGINES:
                self._fall_back(f"{self.requested} runs on the CPU only, and this front end is on {self.device}")

    @property
    def bf16(self) -> bool:
        return self.engine == "eager-bf16"

    def describe(self) -> dict:
        c = self.model.config
        return {
            "weights": str(self.weights),
            "sha256": self.digest,
            "shipped": self.weights.resolve() in (SHIPPED_WEIGHTS, SHIPPED_YCBV_WEIGHTS),
            "trunk": c.trunk,
            "input": c.input + ("+depth" if c.depth else ""),
            "n_hypotheses": c.n_hypotheses,
            "classes": list(c.classes),
            "hypothesis_weights": "equal" if self.equal_weights else "learned",
            "uncertainty": "learned" if c.uncertainty else None,  # per-hypothesis covariances from the model
            "weight_calibration": self.calibration,
            "depth_check": {
                "frames_scored": self.depth_frames[0],
                "frames_without_depth": self.depth_frames[1],
                "note": None
                if self.calibration is None or not self.depth_frames[1]
                else "frames without depth keep the network's weight (re-tempered on renders)",
            },
            "model_offsets": sorted(self.offsets),  # classes whose dataset model sits in another frame (registered)
            "skipped_classes": dict(self.skipped_classes),
            "engine": {
                "mode": self.engine,  # None: no frame with detections yet
                "requested": self.requested,
                "chosen_on": self.chosen_on,
                "ms_per_frame": dict(self.timings_ms),
                "max_difference_from_fp32": dict(self.differences),
                "tolerance": tolerance(),
                "fallback": self.fallback,
                "onnx": self._onnx,
                "device": self.device,
                "cpu": cpu_description(),
                "torch_threads": self.torch.get_num_threads(),
            },
        }

    def __str__(self) -> str:
        d = self.describe()
        return f"MHPE {d['trunk']} {d['input']} N={d['n_hypotheses']} ({'shipped model' if d['shipped'] else self.weights}, sha256 {d['sha256']}, {d['hypothesis_weights']} weights)"

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def _fall_back(self, why: str) -> None:
        self.fallback = why if self.fallback is None else f"{self.fallback}; {why}"
        instead = "using the torch modes instead" if self.requested in GRAPH_ENGINES else "measuring the other modes"
        log.warning("%s: MHPE engine: %s; %s", self.weights, why, instead)

    # --- modes ------------------------------------------------------------------------------

    def _candidates(self) -> list[str]:
        """The modes to measure (auto), or the forced one; exports the ONNX file where a graph
        engine is wanted. Graph engines whose package is missing are left out, said once."""
        want = self.requested
        if want in ("eager-fp32", "eager-bf16"):
            return [want]
        graph = [want] if want in GRAPH_ENGINES else [m for m in GRAPH_ENGINES if m != "openvino-bf16" or cpu_has_bf16()]
        if self.model.config.input != "crop":
            self._fall_back(f"{' and '.join(graph)} run crop models only, and this is a whole-image model")
            graph = []
        graph = [m for m in graph if self._installed(m)]
        if graph and self._export() is None:
            graph = []
        if want in GRAPH_ENGINES:
            return graph or self._torch_modes()
        return self._torch_modes() + graph

    @staticmethod
    def _torch_modes() -> list[str]:
        return ["eager-fp32"] + (["eager-bf16"] if cpu_has_bf16() else [])

    def _installed(self, mode: str) -> bool:
        from workbench.frontends.mhpe.engine import ONNXRUNTIME_PIN, OPENVINO_PIN

        package, pin = ("onnxruntime", ONNXRUNTIME_PIN) if mode == "onnxruntime" else ("openvino", OPENVINO_PIN)
        try:
            __import__(package)
        except ImportError:
            if f"{package} is not installed" not in (self.fallback or ""):
                self._fall_back(f"{package} is not installed (pip install {pin})")
            return False
        return True

    def _export(self) -> Path | None:
        """The exported ONNX file (exported now or found in the cache); None, said once, if it fails."""
        from workbench.frontends.mhpe.engine import ONNX_PIN, cache_dir, export_onnx

        if self._onnx is not None:
            return Path(self._onnx["file"])
        cache = self.cache or cache_dir()
        try:
            path, exported = export_onnx(self.model, self.sha256, cache)
        except ImportError as exc:
            self._fall_back(f"exporting to ONNX needs the {exc.name or 'onnx'} package (pip install {ONNX_PIN})")
            return None
        except Exception as exc:  # noqa: BLE001  (any exporter failure: torch mode, said once)
            self._fall_back(f"the ONNX export into {cache} failed ({type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''})")
            return None
        self._onnx = {"file": str(path), "exported_now": exported}
        log.info("%s: MHPE engine: %s %s", self.weights, "exported" if exported else "reusing", path)
        return path

    def _start(self, mode: str) -> bool:
        """`mode`'s network loaded (a damaged cached file exported again, once); False, said, if it cannot be."""
        from workbench.frontends.mhpe.engine import graph_network

        if mode not in GRAPH_ENGINES or mode in self._graph:
            return True
        path = self._export()
        if path is None:
            return False
        threads = self.torch.get_num_threads()
        try:
            self._graph[mode] = graph_network(mode, path, threads)
        except Exception as exc:  # noqa: BLE001  (a damaged cache file: export it again, once)
            if self._onnx is None or self._onnx["exported_now"]:
                self._fall_back(f"{mode} could not load {path} ({type(exc).__name__})")
                return False
            path.unlink(missing_ok=True)  # the modes loaded from it keep their copy in memory
            self._onnx = None
            try:
                path = self._export()
                self._graph[mode] = graph_network(mode, path, threads)
            except Exception as exc2:  # noqa: BLE001
                self._fall_back(f"{mode} could not load {path} ({type(exc2).__name__})")
                return False
        self._onnx = {**(self._onnx or {}), **{m: net.version for m, net in self._graph.items()}}
        return True

    def _model_for(self, mode: str):
        if mode == "eager-bf16" and mode not in self._models:
            import copy

            self._models[mode] = copy.deepcopy(self.model).to(memory_format=self.torch.channels_last)
        return self._models.get(mode, self.model)

    def _run(self, mode: str, frame: Frame, dets: list) -> list[PoseHypotheses]:
        """One frame's hypotheses in `mode`, from the frame's arrays on."""
        torch = self.torch
        # ONNX Runtime has its own threads; the torch glue around it (a few small ops on R crops)
        # runs on one: OpenMP's fork-join costs more than it saves there, and on a loaded machine
        # each parallel region waits out a time slice (2 threads beside a nice'd job: 210 ms of
        # glue a frame, one thread: 8 ms)
        threads = torch.get_num_threads()
        graph = self._graph.get(mode)
        if mode in GRAPH_ENGINES and graph is None:
            raise RuntimeError(f"MHPE engine {mode} was not started")  # never the torch model under its name
        if graph is not None:
            torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                img, boxes, bidx, cls, K, depth = self._tensors(frame, dets)
                if graph is not None:
                    m = self.model
                    size = torch.tensor(img.shape[-1:-3:-1], dtype=boxes.dtype)
                    rgb, d = m.crop(img, boxes, bidx, depth if m.config.depth else None)
                    x, z_box = m.crop_input(rgb, d, cls)
                    rot, trans, weight = graph(x, m.geometry(boxes, size, cls, K))
                    out = m.decode(rot, trans, weight, boxes, cls, K, z_box)
                else:
                    m = self._model_for(mode)
                    bf16 = mode == "eager-bf16"
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        if bf16 and m.config.input == "image":  # crop models convert their crops instead
                            img = img.contiguous(memory_format=torch.channels_last)
                        out = m(img, boxes, bidx, cls, K, depth)
                return self._hypotheses(frame, dets, *out)
        finally:
            torch.set_num_threads(threads)

    def _choose(self, frame: Frame, dets: list) -> None:
        import time

        from workbench.frontends.mhpe import engine

        modes = self._candidates()
        self.chosen_on = f"frame {frame.index}" + (f" ({frame.source})" if frame.source else "") + f", {len(dets)} detections"
        key = engine.choice_key(self.sha256, modes, self.torch.get_num_threads())
        known = engine.read_choice(self.cache or engine.cache_dir(), key) if len(modes) > 1 else None
        if known is not None and known["engine"] in modes and self._start(known["engine"]):
            # measured before on this machine: the same mode, so the same hypotheses run to run
            self.engine, self.timings_ms, self.differences = known["engine"], known["ms_per_frame"], known["max_difference_from_fp32"]
            self.chosen_on = f"{known['chosen_on']} (measured {known['when']}, kept for this machine)"
            return
        modes = [m for m in modes if self._start(m)] or self._torch_modes()
        if len(modes) == 1:
            self.engine = modes[0]
            return
        ref = None
        for mode in modes:  # warm-up, and each mode's hypotheses
            hyps = self._run(mode, frame, dets)
            if ref is None:
                ref = hyps
            else:
                self.differences[mode] = hypothesis_difference(ref, hyps)
        times = {m: [] for m in modes}
        for _ in range(engine.TIMING_REPEATS):  # in turn, so all modes see the same machine load
            for mode in modes:
                t0 = time.perf_counter()
                self._run(mode, frame, dets)
                times[mode].append(time.perf_counter() - t0)
        self.timings_ms = {m: round(float(np.median(v)) * 1000, 2) for m, v in times.items()}
        ok = [m for m in modes if m == "eager-fp32" or agrees(self.differences[m])]
        self.engine = min(ok, key=self.timings_ms.get)
        engine.write_choice(
            self.cache or engine.cache_dir(),
            key,
            {"engine": self.engine, "ms_per_frame": self.timings_ms, "max_difference_from_fp32": self.differences, "chosen_on": self.chosen_on},
        )
        self._keep_only(modes)
        log.info(
            "%s: MHPE engine %s (%s ms per frame; %s)",
            self.weights,
            self.engine,
            ", ".join(f"{m} {t:.1f}" for m, t in self.timings_ms.items()),
            ", ".join(
                f"{m} {d['rotation_deg']:.2g} deg / {d['translation_rel']:.1e} of the distance{'' if agrees(d) else ': too far'}"
                for m, d in self.differences.items()
            ),
        )

    def _keep_only(self, modes: list[str]) -> None:
        for m in modes:
            if m != self.engine and m in self._models and m != "eager-fp32":
                del self._models[m]
        self._graph = {m: net for m, net in self._graph.items() if m == self.engine}

    # --- frames -----------------------------------------------------------------------------

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        if frame.rgb is None:
            return []
        dets = []
        for d in frame.detections:
            if d.object in self.skipped_classes:
                continue
            if d.object in self.classes:
                dets.append(d)
            else:
                self._warn_once(d.object, "%s: class %r is not among the model's classes; its detections are skipped", self.weights, d.object)
        if not dets:
            return []
        if self.engine is None:
            self._choose(frame, dets)
        self.depth_frames[0 if self._depth_checked(frame) else 1] += 1  # counted here: the engine check runs frames too
        return self._run(self.engine, frame, dets)

    def _depth_checked(self, frame: Frame) -> bool:
        """Whether this frame's weights are checked against its depth (a calibrated model with learned weights, a frame with depth)."""
        return frame.depth is not None and self.calibration is not None and not self.equal_weights

    def _tensors(self, frame: Frame, dets: list) -> tuple:
        torch = self.torch
        depth = None
        if self.model.config.depth:
            if frame.depth is None:
                self._warn_once(
                    "depth",
                    "%s: an RGB-D model, and %s has no depth image: depth falls back to the box-size prior (less accurate)",
                    self.weights,
                    frame.source,
                )
                depth = torch.zeros(1, *frame.rgb.shape[:2], device=self.device)
            else:
                depth = torch.from_numpy(np.asarray(frame.depth, dtype=np.float32))[None].to(self.device)
        img = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None].float().div(255.0).to(self.device)
        boxes = torch.tensor([d.box for d in dets], dtype=torch.float32, device=self.device)
        bidx = torch.zeros(len(dets), dtype=torch.long, device=self.device)
        cls = torch.tensor([self.classes.index(d.object) for d in dets], dtype=torch.long, device=self.device)
        K = torch.tensor([[self.K.fx, self.K.fy, self.K.cx, self.K.cy]] * len(dets), dtype=torch.float32, device=self.device)
        return img, boxes, bidx, cls, K, depth

    def _hypotheses(self, frame: Frame, dets: list, q, t, logits, sigmas=None) -> list[PoseHypotheses]:
        from workbench.core.uncertainty import combine_weights, depth_consistency, pose_covariance, with_unobservable_axis

        torch = self.torch
        q, t = q.double().cpu().numpy(), t.double().cpu().numpy()
        q /= np.linalg.norm(q, axis=-1, keepdims=True)  # bf16 rounding
        sig = None if sigmas is None else sigmas.double().cpu().numpy()
        w = None
        if not self.equal_weights and logits is not None:
            w = torch.softmax(logits.float(), dim=1).double().cpu().numpy().clip(MIN_WEIGHT, None)
        scored = self._depth_checked(frame) and w is not None
        out = []
        for i, d in enumerate(dets):
            poses = np.stack([make_pose(quat_to_matrix(q[i, j]), t[i, j]) for j in range(q.shape[1])])
            off = self.offsets.get(d.object)
            if off is not None:  # the network's pose is of its training mesh's frame
                poses = poses @ off
            covs = None
            if sig is not None:
                axis_sig = with_unobservable_axis(sig[i], self.dataset_models.get(d.object), None if off is None else off[:3, :3])
                covs = np.stack([pose_covariance(poses[j], axis_sig[j], None if off is None else off[:3, :3]) for j in range(len(poses))])
            weights, depth = None if w is None else w[i], None
            if weights is not None and self.calibration is not None:
                surface = self.surfaces.get(d.object)
                if scored and surface is not None:
                    depth = depth_consistency(
                        surface[0],
                        poses,
                        frame.depth,
                        (self.K.fx, self.K.fy, self.K.cx, self.K.cy),
                        self.dataset_models[d.object].diameter,
                        normals_o=surface[1],
                    )
                    weights = combine_weights(w[i], depth, self.calibration["weights"])
                else:
                    weights = combine_weights(w[i], None, self.calibration["weights_without_depth"])
                weights = weights.clip(MIN_WEIGHT, None)
            out.append(PoseHypotheses(d.object, poses, weights, covs, None if w is None else w[i], depth))
        return out


def make_mhpe_frontend(dataset, options: MhpeOptions, seed: int = 0) -> MHPEFrontend:
    from workbench.datasets.base import DatasetError
    from workbench.frontends.mhpe.model import CheckpointError

    if options.weights is None:
        raise DatasetError("--frontend mhpe needs --weights CKPT (train one with python -m workbench.train)")
    try:
        fe = MHPEFrontend(options.weights, dataset.intrinsics, expect_n=options.n, equal_weights=options.equal_weights, engine=options.engine)
    except CheckpointError as exc:
        raise DatasetError(str(exc)) from None
    missing = sorted(set(dataset.models) - set(fe.classes))
    if missing:
        log.warning("%s: the checkpoint knows no %s; those objects get no hypotheses", options.weights, ", ".join(missing))
    register_models(fe, dataset.models)
    return fe


def register_models(fe: MHPEFrontend, models: dict) -> None:
    """Where the weights carry their training meshes' points: each dataset model of a known class
    registered onto them, so hypotheses come out in the dataset's model frame (BOP's ycbv models
    are YCB-Video's, re-centred); a model that fits none is another object, and is skipped."""
    from workbench.core.objects import model_offset, sample_points
    from workbench.core.uncertainty import surface_samples

    fe.dataset_models = dict(models)
    if fe.calibration is not None:
        fe.surfaces = {n: surface_samples(m) for n, m in models.items() if n in fe.classes}
    if fe.class_points is None:
        return
    diam = dict(zip(fe.classes, fe.model.config.diameters))
    for name in sorted(set(models) & set(fe.classes)):
        m = models[name]
        dense = sample_points(m.mesh, 8000) if m.mesh is not None else m.points
        found = model_offset(fe.class_points[name], dense, diam[name])
        if found is None:
            fe.skipped_classes[name] = "the dataset's model does not match the mesh the network was trained on (size or shape)"
            log.warning("%s: %s: %s; its detections get no hypotheses", fe.weights, name, fe.skipped_classes[name])
        elif not np.allclose(found[0], np.eye(4)):
            fe.offsets[name] = found[0]
    if fe.offsets:
        log.info(
            "%s: %d dataset models sit in other frames than the network's training meshes: registered (%s)",
            fe.weights,
            len(fe.offsets),
            ", ".join(sorted(fe.offsets)),
        )
