"""How the MHPE front end runs its network on a CPU, and how it picks the fastest way.

Modes (`ENGINES`):
- "eager-fp32": PyTorch in fp32, the reference every other mode is checked against.
- "eager-bf16": PyTorch, bf16 autocast + channels-last: fast where the CPU has AMX or AVX-512 bf16,
  emulated (slow) elsewhere, so "auto" tries it only where `cpu_has_bf16()`.
- "onnxruntime": the trunk and MLPs (`CropNetwork`) exported to ONNX once per weights file and
  run by ONNX Runtime's CPU provider; crop extraction (RoI Align) and decoding stay in torch.
  Crop models only (the paper's whole-image layout keeps RoI Align between trunk and head).
- "openvino" / "openvino-bf16": the same exported file compiled by OpenVINO's CPU plugin, in f32 /
  in bf16 (offered where the CPU has AMX or AVX-512 bf16, as eager-bf16). OpenVINO's bf16 ran at
  2x ONNX Runtime's fp32 on an AMX CPU; without bf16, its f32 is ONNX Runtime's speed within noise
  (benchmarks/README.md "The front end's engines"). int8 (NNCF) is not offered: on 30 built-in
  frames it was 1.2-1.6 deg from fp32, outside the tolerance.

"auto" (once per machine: the choice is kept in the cache folder's choices.json, keyed by the
weights, the candidates, the thread count, the host, the CPU's flags and the versions, so every
later run there uses the same mode and gets the same hypotheses) runs each candidate on the run's
first frame with detections (one warm-up, then
`TIMING_REPEATS` rounds taken in turn, so every mode sees the same machine load; median) and
takes the fastest whose hypotheses agree with fp32's: every hypothesis within
`MAX_ROTATION_DEG` of rotation and `MAX_TRANSLATION_REL` x its distance from the camera of
translation. Measured on 20 frames of the built-in scene (4 objects each) with the shipped model
(benchmarks/mhpe_engines.py): ONNX Runtime differs from fp32 by float rounding (at most 4e-5 deg,
1e-7 of the distance), bf16 by at most 0.42 deg, 5 mm and 0.07 % of the distance; another
hypothesis (another mode of the pose, a symmetric flip) is tens of degrees away. The tolerance,
1 deg and 0.2 %, passes bf16 with a margin of 2-3x and stops a mode that breaks the network (a
bad export, a wrong input layout). The weights' difference is reported, not tested (bf16: 0.004).

The exported file is cached outside the repository: `$WORKBENCH_CACHE/mhpe`, else
`$XDG_CACHE_HOME/workbench/mhpe`, else `~/.cache/workbench/mhpe`, named by the weights file's
full sha256, the export layout, torch's version and the opset; written atomically, reused when
present, the oldest pruned beyond `MAX_CACHED_FILES`. An ONNX file is a graph of operators and
tensors: loading it runs no Python.
"""

from __future__ import annotations

import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

log = logging.getLogger("workbench.mhpe")

GRAPH_ENGINES = ("onnxruntime", "openvino", "openvino-bf16")  # run the exported ONNX file
ENGINES = ("auto", "eager-fp32", "eager-bf16", *GRAPH_ENGINES)
MAX_ROTATION_DEG = 1.0
MAX_TRANSLATION_REL = 0.002  # of the fp32 hypothesis's distance from the camera
TIMING_REPEATS = 5
ONNX_OPSET = 17
EXPORT_LAYOUT = "crops2"  # CropNetwork's inputs and outputs; change it when they change
MAX_CACHED_FILES = 6  # one exported file per weights file; checkpoints of a training run add up
# The versions tested (pyproject.toml): what the fallback note tells a person to install.
ONNXRUNTIME_PIN = "onnxruntime==1.31.1"
ONNX_PIN = "onnx==1.23.2"
OPENVINO_PIN = "openvino==2026.5.1"


def choice_key(sha256: str, modes: list[str], threads: int) -> str:
    """What a measured choice holds for: these weights, candidates, thread count, CPU and versions."""
    import platform

    import torch

    flags = ",".join(sorted(cpu_flags() & {"amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni", "avx512f", "avx2"}))
    versions = [f"torch {torch.__version__}"]
    for package in ("onnxruntime", "openvino"):
        if any(m.startswith(package) for m in modes):
            versions.append(f"{package} {_version(package)}")
    return "|".join([sha256, "+".join(modes), str(threads), platform.node(), flags, *versions])


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "-"


def read_choice(cache: Path, key: str) -> dict | None:
    """The mode "auto" measured before for `key`, so that every run on a machine uses the same mode
    (and gets the same hypotheses); None if there is none or the file is unreadable."""
    import json

    try:
        entry = json.loads((Path(cache) / "choices.json").read_text()).get(key)
    except (OSError, ValueError, AttributeError):
        return None
    return entry if isinstance(entry, dict) and isinstance(entry.get("engine"), str) else None


def write_choice(cache: Path, key: str, entry: dict) -> None:
    import json
    import time

    path = Path(cache) / "choices.json"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            known = json.loads(path.read_text())
            known = known if isinstance(known, dict) else {}
        except (OSError, ValueError):
            known = {}
        known[key] = {**entry, "when": time.strftime("%Y-%m-%d %H:%M")}
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps(known, indent=1))
        tmp.replace(path)
    except OSError as exc:  # a read-only home: measured again next time
        log.warning("could not keep the MHPE engine choice in %s (%s)", path, exc.strerror or exc)


def cache_dir() -> Path:
    root = os.environ.get("WORKBENCH_CACHE")
    if root:
        return Path(root) / "mhpe"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"  # the XDG spec ignores relative paths
    return base / "workbench" / "mhpe"


def cpu_has_bf16() -> bool:
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def cpu_description() -> dict:
    """The CPU's name and the flags that decide which mode is fast."""
    name = "unknown CPU"
    try:
        name = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    wanted = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")
    flags = cpu_flags()
    return {"name": name, "cores": os.cpu_count(), "flags": [f for f in wanted if f in flags]}


# --- ONNX export and ONNX Runtime ---------------------------------------------------------


def crop_network(model):
    """The part of a crop model an inference engine runs: trunk input (R, C, S, S) and head
    geometry (R, G) -> raw rotation, translation (and weight) outputs."""
    import torch

    class CropNetwork(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x, geo):
            out = self.net.network(self.net.trunk(x).flatten(1), geo)
            return out if out[2] is not None else out[:2]

    return CropNetwork(model).eval()


def onnx_file(sha256: str, cache: Path) -> Path:
    import torch

    return Path(cache) / f"{sha256}-{EXPORT_LAYOUT}-torch{torch.__version__}-opset{ONNX_OPSET}.onnx"


def export_onnx(model, sha256: str, cache: Path) -> tuple[Path, bool]:
    """The model's CropNetwork as an ONNX file in `cache`: (path, True) when exported now,
    (path, False) when the file was there. ImportError when the `onnx` package is missing."""
    import torch

    path = onnx_file(sha256, cache)
    if path.is_file():
        return path, False
    import onnx  # noqa: F401  (torch's exporter needs it; raise the plain ImportError here)

    c = model.config
    k = len(c.classes)
    x = torch.zeros(2, 4 if c.depth else 3, c.crop_size, c.crop_size)
    geo = torch.zeros(2, 6 + k)
    outputs = ["rot", "trans"] + (["extras"] if c.weight_branch or c.uncertainty else [])
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(
                crop_network(model),
                (x, geo),
                tmp,
                dynamo=False,
                opset_version=ONNX_OPSET,
                input_names=["x", "geo"],
                output_names=outputs,
                dynamic_axes={n: {0: "R"} for n in ["x", "geo", *outputs]},
            )
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide it from other users of a shared cache
        os.replace(tmp, path)  # another process exporting the same file at once is harmless
    finally:
        Path(tmp).unlink(missing_ok=True)
    _prune(path.parent, keep=path)
    return path, True


def _prune(cache: Path, keep: Path) -> None:
    files = sorted((p for p in cache.glob("*.onnx") if p != keep), key=lambda p: p.stat().st_mtime, reverse=True)
    for p in files[MAX_CACHED_FILES - 1 :]:
        p.unlink(missing_ok=True)


class OrtNetwork:
    """CropNetwork run by ONNX Runtime (CPUExecutionProvider), torch tensors in and out."""

    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, threads)
        so.inter_op_num_threads = 1
        # ORT's idle threads spin by default, taking the cores from torch and the back ends
        # between frames (ORT itself was slower spinning on 2 busy cores:
        # 53 vs 32 ms a frame)
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.version = ort.__version__
        self.path = Path(path)

    def __call__(self, x, geo):
        return _outputs(self.session.run(None, _inputs(x, geo)))


def _inputs(x, geo) -> dict:
    return {"x": x.float().contiguous().numpy(), "geo": geo.float().contiguous().numpy()}


def _outputs(arrays: list) -> tuple:
    """rotation, translation and the extras (weight, uncertainty; None where the model has none) as torch tensors."""
    import torch

    outs = [torch.from_numpy(np.asarray(a)) for a in arrays]
    return outs[0], outs[1], outs[2] if len(outs) > 2 else None


class OpenVinoNetwork:
    """CropNetwork compiled by OpenVINO's CPU plugin in f32 or bf16, torch tensors in and out.
    `path`: the exported file, or an openvino.Model made of it (benchmarks/mhpe_engines.py's int8)."""

    def __init__(self, path, threads: int, bf16: bool = False):
        import openvino as ov

        config = {
            # explicit: on a bf16 CPU OpenVINO would pick bf16 by itself
            "INFERENCE_PRECISION_HINT": "bf16" if bf16 else "f32",
            "INFERENCE_NUM_THREADS": max(1, threads),
            "PERFORMANCE_HINT": "LATENCY",
            # not pinned to cores: the back ends and the tables' thread share them
            "ENABLE_CPU_PINNING": False,
        }
        self.compiled = ov.Core().compile_model(str(path) if isinstance(path, (str, Path)) else path, "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.version = ov.get_version()

    def __call__(self, x, geo):
        r = self.request.infer(_inputs(x, geo))
        return _outputs([r[o] for o in self.compiled.outputs])


def graph_network(mode: str, path: Path, threads: int):
    """The network of a GRAPH_ENGINES mode over the exported file `path`."""
    if mode == "onnxruntime":
        return OrtNetwork(path, threads)
    return OpenVinoNetwork(path, threads, bf16=mode == "openvino-bf16")


# --- comparing modes ----------------------------------------------------------------------


def hypothesis_difference(ref: list, other: list) -> dict:
    """The largest differences between two front ends' hypotheses of the same frame (lists of
    PoseHypotheses, same objects in the same order): rotation angle (degrees), translation
    (metres, and relative to the reference's distance from the camera), weight."""
    if [h.object for h in ref] != [h.object for h in other] or any(len(a.poses) != len(b.poses) for a, b in zip(ref, other)):
        return {"rotation_deg": float("inf"), "translation_m": float("inf"), "translation_rel": float("inf"), "weight": float("inf")}
    rot = dt = rel = dw = 0.0
    for a, b in zip(ref, other):
        Ra, Rb = a.poses[:, :3, :3], b.poses[:, :3, :3]
        cos = (np.einsum("nij,nij->n", Ra, Rb) - 1.0) / 2.0  # trace(Ra^T Rb)
        rot = max(rot, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max()))
        d = np.linalg.norm(a.poses[:, :3, 3] - b.poses[:, :3, 3], axis=1)
        dt = max(dt, float(d.max()))
        rel = max(rel, float((d / np.maximum(np.linalg.norm(a.poses[:, :3, 3], axis=1), 1e-9)).max()))
        if a.weights is not None and b.weights is not None:
            dw = max(dw, float(np.abs(a.weights - b.weights).max()))
    return {"rotation_deg": rot, "translation_m": dt, "translation_rel": rel, "weight": dw}


def agrees(diff: dict) -> bool:
    return diff["rotation_deg"] <= MAX_ROTATION_DEG and diff["translation_rel"] <= MAX_TRANSLATION_REL


def tolerance() -> dict:
    return {"rotation_deg": MAX_ROTATION_DEG, "translation_rel": MAX_TRANSLATION_REL}
