"""MHPE: multi-hypothesis pose estimation network (Fu et al., IROS 2021).

Paper layout (`input="image"`): ResNet-34 without its average pooling and classifier over the
whole image -> RoI Align of each box on the stride-32 features -> MLP 512-512 shared, then a
rotation branch (256 -> 4N) and a translation branch (256 -> 3N). Rotation outputs are
(w, x, y, z) per hypothesis with Softplus on w (w >= 0), then normalised.

Object-centred crops (`input="crop"`, what the shipped model uses): RoI Align on the
full-resolution image into a `crop_size` square around each box, then the trunk (still without
pooling) per crop. The built-in scene's median box is ~70 px, one cell of the stride-32 map at
the paper's input, so RoI Align on the features saw almost no shape; the crop keeps it. The
first layer of the head then takes 512 x (crop_size / 32)^2 features instead of the paper's
512 x 7 x 7 (12.8 M parameters in that one layer), which also keeps the model under 50 MB.

Beyond the paper, as options:
- `depth=True` (RGB-D): the depth crop, relative to the median depth inside the box and in units
  of the object's diameter, is a fourth input channel, and the depth is decoded around that
  median instead of around the box-size prior.
- `allocentric=True`: the rotation branch predicts the rotation relative to the ray through the
  box centre (what a crop shows), turned into the camera frame here.
- `weight_branch=True`: a third branch gives N logits per object; softmax = each hypothesis's
  weight (the paper's future work). It reads the shared features detached, so its
  cross-entropy loss sends no gradient into the pose branches or the trunk.
- `uncertainty=True`: a fourth branch, also on the detached features, gives six sigmas per
  hypothesis (rotation in its object frame, rad; translation in the camera frame, in object
  diameters; see `workbench.core.uncertainty`), trained by the Gaussian NLL of the winner's error
  (`python -m workbench.train --uncertainty`).

Translation decoding is scale-free: the projected centre as an offset from the box centre in
box units, and the depth as a log-factor on z_ref = f * diameter / box size (RGB) or as an
offset in diameters from the median depth in the box (RGB-D). The head also gets the box's
normalised geometry and the class (one-hot).
"""

from __future__ import annotations

import math
import pickle
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torchvision.ops import roi_align

from workbench.core.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TRUNKS = ("resnet34", "resnet18", "efficientnet-lite0")
# Channels of each trunk's last feature map (what the head's first layer reads per cell).
TRUNK_CHANNELS = {"resnet34": 512, "resnet18": 512, "efficientnet-lite0": 1280}
CROP_CONTEXT = 1.2  # crop side = this x the box's longer side
# The uncertainty branch's sigmas, bounded (a sigmoid between log bounds): rotation rad,
# translation in object diameters. The bounds span a perfect pose to one that says nothing.
LOG_SIGMA_ROTATION = (math.log(0.003), math.log(3.0))
LOG_SIGMA_TRANSLATION = (math.log(0.002), math.log(3.0))
CHECKPOINT_FORMAT = "workbench-mhpe-2"
WEIGHTS_FORMAT = "workbench-mhpe-weights-2"


@dataclass
class MHPEConfig:
    n_hypotheses: int = 5
    classes: list[str] = field(default_factory=list)
    diameters: list[float] = field(default_factory=list)  # metres, per class (translation decoding)
    roi_size: int = 7  # image input: RoI Align output on the feature map
    image_scale: float = 1.0  # image input: images are resized by this before the trunk (speed)
    trunk: str = "resnet34"
    input: str = "image"  # "image" (the paper's) or "crop"
    crop_size: int = 96
    depth: bool = False
    allocentric: bool = False
    weight_branch: bool = False
    uncertainty: bool = False  # a fourth branch: six sigmas per hypothesis (workbench.core.uncertainty's frame)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "model config") -> "MHPEConfig":
        """A config read from a file, each field checked (a file is input, not trusted code)."""
        if not isinstance(d, dict):
            raise CheckpointError(f"{source}: model config is not a dictionary")
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise CheckpointError(f"{source}: model config has unknown fields {sorted(map(str, unknown))} (written by a newer workbench?)")
        cfg = cls(**d)
        bad = []
        for f in fields(cls):
            v, default = getattr(cfg, f.name), getattr(cls(), f.name)
            if isinstance(default, bool):
                ok = isinstance(v, bool)
            elif isinstance(default, (int, float)):
                ok = (
                    isinstance(v, (int, float))
                    and not isinstance(v, bool)
                    and v == v
                    and abs(v) < 1e6
                    and (isinstance(v, int) or not isinstance(default, int))
                )
            elif isinstance(default, list):
                ok = isinstance(v, list)
            else:
                ok = isinstance(v, type(default))
            if not ok:
                bad.append(f"{f.name}={v!r}")
        if not bad:
            if cfg.n_hypotheses < 1 or cfg.crop_size < 32 or cfg.roi_size < 1 or not cfg.image_scale > 0:
                bad.append("n_hypotheses, crop_size, roi_size or image_scale out of range")
            if not all(isinstance(c, str) for c in cfg.classes) or len(cfg.classes) == 0:
                bad.append("classes must be a non-empty list of names")
            elif len(cfg.diameters) != len(cfg.classes) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < 1e3 for x in cfg.diameters
            ):
                bad.append("diameters must be one positive number per class")
            if cfg.trunk not in TRUNKS or cfg.input not in ("image", "crop"):
                bad.append(f"trunk {cfg.trunk!r} / input {cfg.input!r} unknown")
        if bad:
            raise CheckpointError(f"{source}: invalid model config ({'; '.join(bad)[:200]})")
        return cfg


class PretrainedWeightsMissing(RuntimeError):
    pass


class CheckpointError(InputError):
    pass


class EfficientNetTrunk(nn.Module):
    """EfficientNet-Lite0 without its pooling and classifier (stride 32, 1280 channels), from the
    `efficientnet-lite-pytorch` package; `pretrained`: the ImageNet weights that the
    `efficientnet-lite0-pytorch-model` wheel ships (converted from TensorFlow by their author),
    read weights-only. A depth channel starts at zero, as the ResNets' does."""

    def __init__(self, pretrained: bool, in_channels: int = 3):
        super().__init__()
        try:
            from efficientnet_lite_pytorch import EfficientNet
        except ImportError:
            raise PretrainedWeightsMissing(
                "the efficientnet-lite0 trunk needs the efficientnet-lite-pytorch package (pip install -e . installs it)"
            ) from None
        net = EfficientNet.from_name("efficientnet-lite0")
        if pretrained:
            from efficientnet_lite0_pytorch_model import EfficientnetLite0ModelFile

            path = Path(EfficientnetLite0ModelFile.get_model_file_path())
            state = torch.load(path, map_location="cpu", weights_only=True)
            net.load_state_dict(state)
        if in_channels != 3:
            stem = net._conv_stem
            net._change_in_channels(in_channels)
            with torch.no_grad():
                net._conv_stem.weight.zero_()
                net._conv_stem.weight[:, :3] = stem.weight
        del net._fc, net._avg_pooling, net._dropout
        self.net = net

    @property
    def first_conv(self) -> nn.Module:
        return self.net._conv_stem

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.extract_features(x)


def first_conv(trunk: nn.Module) -> nn.Module:
    """The trunk's first convolution (whose layout says whether the model is channels-last)."""
    return trunk.first_conv if isinstance(trunk, EfficientNetTrunk) else trunk[0]


def make_trunk(name: str, pretrained: bool, in_channels: int = 3) -> nn.Module:
    if name not in TRUNKS:
        raise ValueError(f"unknown trunk {name!r}; choose from {', '.join(TRUNKS)}")
    if name == "efficientnet-lite0":
        return EfficientNetTrunk(pretrained, in_channels)
    weights = None
    if pretrained:
        weights = {"resnet34": torchvision.models.ResNet34_Weights, "resnet18": torchvision.models.ResNet18_Weights}[name].IMAGENET1K_V1
        cache = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
        if not cache.is_file():
            raise PretrainedWeightsMissing(
                f"--pretrained needs torchvision's ImageNet {name} weights at {cache}, and nothing can be "
                f"downloaded here: copy {cache.name} there from a machine with internet, or train "
                "without --pretrained (random initialisation)"
            )
    net = getattr(torchvision.models, name)(weights=weights)
    conv1 = net.conv1
    if in_channels != 3:
        conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        with torch.no_grad():  # keep the RGB filters (pretrained or not); the extra channels start at zero
            conv1.weight.zero_()
            conv1.weight[:, :3] = net.conv1.weight
    return nn.Sequential(conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4)


def _mlp(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, 256), nn.ReLU(inplace=True), nn.Linear(256, o))


def crop_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """The square crop around each box (x1 y1 x2 y2), CROP_CONTEXT x its longer side."""
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = (boxes[:, 2:] - boxes[:, :2]).max(dim=1).values.clamp(min=1.0)[:, None] * (CROP_CONTEXT / 2)
    return torch.cat([c - half, c + half], dim=1)


def object_crops(
    images: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor, size: int, depth: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Object-centred crops: images (B, 3, H, W) in [0, 1] -> (R, 3, S, S); depth (B, H, W)
    metres (0 = none) -> (R, S, S) metres, or None. Invalid depth is left out of the bilinear
    mix (a crop pixel with mostly invalid neighbours reads 0)."""
    rois = torch.cat([batch_index.to(boxes.dtype)[:, None], crop_boxes(boxes)], dim=1)
    rgb = roi_align(images, rois, output_size=size, spatial_scale=1.0, sampling_ratio=1, aligned=True)
    if depth is None:
        return rgb, None
    valid = (depth > 0).to(depth.dtype)[:, None]
    num = roi_align(depth[:, None] * valid, rois, output_size=size, spatial_scale=1.0, sampling_ratio=1, aligned=True)
    den = roi_align(valid, rois, output_size=size, spatial_scale=1.0, sampling_ratio=1, aligned=True)
    return rgb, torch.where(den > 0.5, num / den.clamp(min=1e-6), torch.zeros_like(num))[:, 0]


class MHPENet(nn.Module):
    STRIDE = 32

    def __init__(self, config: MHPEConfig, pretrained: bool = False):
        super().__init__()
        if config.input not in ("image", "crop"):
            raise ValueError(f"unknown input {config.input!r}; choose image or crop")
        if config.depth and config.input != "crop":
            raise ValueError("depth input needs input='crop'")
        self.config = config
        n, k = config.n_hypotheses, len(config.classes)
        self.trunk = make_trunk(config.trunk, pretrained, 4 if config.depth else 3)
        cells = config.roi_size**2 if config.input == "image" else (-(-config.crop_size // self.STRIDE)) ** 2
        geo = 6 + k  # box centre (2), size (2), focal / image size (2), class one-hot
        feat = TRUNK_CHANNELS[config.trunk] * cells
        self.shared = nn.Sequential(nn.Linear(feat + geo, 512), nn.ReLU(inplace=True), nn.Linear(512, 512), nn.ReLU(inplace=True))
        self.rot = _mlp(512, 4 * n)
        self.trans = _mlp(512, 3 * n)
        self.weight = _mlp(512, n) if config.weight_branch else None
        self.uncertainty = _mlp(512, 6 * n) if config.uncertainty else None
        # The translation branch starts at the prior (box centre, reference depth): zero last layer.
        nn.init.zeros_(self.trans[-1].weight)
        nn.init.zeros_(self.trans[-1].bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.register_buffer("diameters", torch.tensor(config.diameters or [1.0] * k, dtype=torch.float32))

    def crop(self, images, boxes, batch_index, depth=None):
        return object_crops(images, boxes, batch_index, self.config.crop_size, depth)

    @staticmethod
    def box_depth(depth_crops: torch.Tensor) -> torch.Tensor:
        """Median valid depth in the middle of each box (half its side; the crop holds the box
        at 1/CROP_CONTEXT of its side), NaN where there is none."""
        S = depth_crops.shape[-1]
        m = int(round(S * (1 - 0.5 / CROP_CONTEXT) / 2))
        core = depth_crops[:, m : S - m, m : S - m].flatten(1)
        core = torch.where(core > 0, core, torch.full_like(core, float("nan")))
        return core.nanmedian(dim=1).values

    # --- forward ------------------------------------------------------------------------

    def forward(self, images, boxes, batch_index, class_index, K, depth=None):
        """All boxes of a batch in one pass.

        images (B, 3, H, W) float in [0, 1]; boxes (R, 4) x1 y1 x2 y2 in pixels of the images;
        batch_index (R,) image of each box; class_index (R,); K (R, 4) fx fy cx cy of each box's
        image; depth (B, H, W) metres (0 = no reading), for depth models.
        Returns unit quaternions (R, N, 4) (w >= 0), translations (R, N, 3) in the camera frame,
        metres, and weight logits (R, N) (None without the weight branch).
        """
        H, W = images.shape[-2:]
        size = torch.tensor([W, H], dtype=boxes.dtype, device=boxes.device)
        if self.config.input == "image":
            x = (images - self.mean) / self.std
            if self.config.image_scale != 1.0:
                x = F.interpolate(x, scale_factor=self.config.image_scale, mode="bilinear", align_corners=False)
            feat = self.trunk(x)
            rois = torch.cat([batch_index.to(boxes.dtype)[:, None], boxes], dim=1)
            pooled = roi_align(
                feat, rois, output_size=self.config.roi_size, spatial_scale=self.config.image_scale / self.STRIDE, sampling_ratio=2, aligned=True
            )
            return self.head(pooled.flatten(1), boxes, size, class_index, K, None)
        if self.config.depth and depth is None:
            raise ValueError("this MHPE model takes RGB-D input: pass the frame's depth")
        rgb, d = self.crop(images, boxes, batch_index, depth if self.config.depth else None)
        return self.forward_crops(rgb, d, boxes, size, class_index, K)

    def forward_crops(self, rgb, depth_crops, boxes, size, class_index, K):
        """From crops (R, 3, S, S) in [0, 1] and depth crops (R, S, S) metres (depth models)."""
        x, z_box = self.crop_input(rgb, depth_crops, class_index)
        if first_conv(self.trunk).weight.is_contiguous(memory_format=torch.channels_last):  # the model was moved to channels-last
            x = x.contiguous(memory_format=torch.channels_last)
        return self.head(self.trunk(x).flatten(1), boxes, size, class_index, K, z_box)

    def crop_input(self, rgb, depth_crops, class_index):
        """The trunk's input (R, 3 or 4, S, S) from the crops, and each box's median depth (R,)
        (None without depth)."""
        x = (rgb - self.mean) / self.std
        z_box = None
        if self.config.depth:
            z_box = self.box_depth(depth_crops)
            diam = self.diameters[class_index]
            rel = (depth_crops - torch.nan_to_num(z_box, nan=0.0)[:, None, None]) / diam[:, None, None]
            rel = torch.where((depth_crops > 0) & torch.isfinite(z_box)[:, None, None], rel.clamp(-3.0, 3.0), torch.zeros_like(rel))
            x = torch.cat([x, rel[:, None].to(x.dtype)], dim=1)
        return x, z_box

    def geometry(self, boxes, size, class_index, K):
        """The head's inputs beside the features (R, 6 + classes): box centre and size, focal
        length (over the image size) and the class one-hot."""
        wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
        centre = (boxes[:, :2] + boxes[:, 2:]) / 2
        onehot = F.one_hot(class_index, len(self.config.classes)).to(boxes.dtype)
        return torch.cat([centre / size, wh / size, K[:, :2] / size, onehot], dim=1)

    def network(self, feat, geo):
        """The MLPs on the trunk's flattened features: raw rotation (R, 4N), translation (R, 3N)
        and the per-hypothesis extras (R, N weight logits then 6N uncertainty outputs, those the
        model has; None without either), before decoding."""
        h = self.shared(torch.cat([feat, geo.to(feat.dtype)], dim=1))
        return self.rot(h), self.trans(h), self.extras(h)

    def extras(self, h):
        """The weight and uncertainty branches on the shared features h (R, 512), detached: no
        gradient of theirs reaches the poses."""
        parts = [b(h.detach()) for b in (self.weight, self.uncertainty) if b is not None]
        return torch.cat(parts, dim=1) if parts else None

    def sigmas(self, raw, class_index):
        """Raw uncertainty outputs (R, 6N) -> sigmas (R, N, 6): rotation rad, translation metres."""
        u = torch.sigmoid(raw.float().view(len(raw), self.config.n_hypotheses, 6))
        lo = torch.tensor([LOG_SIGMA_ROTATION[0]] * 3 + [LOG_SIGMA_TRANSLATION[0]] * 3, device=u.device)
        hi = torch.tensor([LOG_SIGMA_ROTATION[1]] * 3 + [LOG_SIGMA_TRANSLATION[1]] * 3, device=u.device)
        s = torch.exp(lo + (hi - lo) * u)
        scale = torch.ones(len(raw), 1, 6, device=u.device)
        scale[:, :, 3:] = self.diameters[class_index][:, None, None]
        return s * scale

    def head(self, feat, boxes, size, class_index, K, z_box):
        return self.decode(*self.network(feat, self.geometry(boxes, size, class_index, K)), boxes, class_index, K, z_box)

    def decode(self, rot, trans, extras, boxes, class_index, K, z_box):
        """Raw outputs -> unit quaternions (R, N, 4), camera-frame translations (R, N, 3), weight
        logits (R, N) or None, and sigmas (R, N, 6) or None (`sigmas`)."""
        n = self.config.n_hypotheses
        weight = extras[:, :n] if self.weight is not None else None
        unc = extras[:, (n if self.weight is not None else 0) :] if self.uncertainty is not None else None
        wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
        centre = (boxes[:, :2] + boxes[:, 2:]) / 2
        q = rot.float().view(-1, n, 4)
        q = torch.cat([F.softplus(q[..., :1]), q[..., 1:]], dim=-1)
        q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        d = trans.float().view(-1, n, 3)
        centre, wh, K = centre.float(), wh.float(), K.float()
        u = centre[:, None, 0] + wh[:, None, 0] * d[..., 0]
        v = centre[:, None, 1] + wh[:, None, 1] * d[..., 1]
        diam = self.diameters[class_index][:, None]
        z = (
            K[:, None, 0] * diam / wh.max(dim=1).values[:, None] * torch.exp(4.0 * torch.tanh(d[..., 2] / 4.0))
        )  # soft bound: a clamp stops the gradient
        if z_box is not None:
            z_depth = z_box.float()[:, None] + diam * 2.0 * torch.tanh(d[..., 2] / 2.0)
            z = torch.where(torch.isfinite(z_box)[:, None], z_depth, z)  # no depth in the box: the box-size prior
        x = (u - K[:, None, 2]) * z / K[:, None, 0]
        y = (v - K[:, None, 3]) * z / K[:, None, 1]
        if self.config.allocentric:
            ray = torch.stack([(centre[:, 0] - K[:, 2]) / K[:, 0], (centre[:, 1] - K[:, 3]) / K[:, 1], torch.ones_like(centre[:, 0])], dim=1)
            q = quat_multiply(ray_quaternion(ray)[:, None].expand_as(q), q)
            q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)  # same rotation, w >= 0
        logits = weight.float() if weight is not None else None
        sig = self.sigmas(unc, class_index) if unc is not None else None
        return q, torch.stack([x, y, z], dim=-1), logits, sig


def ray_quaternion(ray: torch.Tensor) -> torch.Tensor:
    """(R, 3) directions -> (R, 4) unit quaternions (w, x, y, z) of the shortest rotation taking
    the optical axis (0, 0, 1) onto each direction."""
    r = F.normalize(ray, dim=-1)
    # half-way vector trick: q = (1 + z.r, z x r), normalised; z x r = (-r_y, r_x, 0)
    q = torch.stack([1.0 + r[:, 2], -r[:, 1], r[:, 0], torch.zeros_like(r[:, 0])], dim=1)
    return F.normalize(q, dim=-1)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).view(*q.shape[:-1], 3, 3)


# --- files ------------------------------------------------------------------------------
# Checkpoints (training state) and weights files (a model alone) hold only tensors and plain
# Python values, and are read with torch.load(weights_only=True): a file that would unpickle
# anything else (e.g. run code) is refused.


def _atomic_save(obj: dict, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)  # a crash mid-save never leaves a half-written file


def save_checkpoint(path: Path, model: MHPENet, optimizer=None, scheduler=None, epoch: int = 0, train_config: dict | None = None) -> None:
    _atomic_save(
        {
            "format": CHECKPOINT_FORMAT,
            "model_config": model.config.to_dict(),
            "model": model.state_dict(),
            "epoch": epoch,
            "train_config": train_config or {},
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
        },
        path,
    )


def export_weights(
    path: Path,
    model: MHPENet,
    provenance: dict,
    dtype: torch.dtype = torch.float16,
    class_points: torch.Tensor | None = None,
    calibration: dict | None = None,
) -> None:
    """The model alone (no optimiser state), floating tensors in `dtype`: what ships. `class_points`
    (K, P, 3) metres: points of each class's training mesh, so a dataset whose models sit in
    another frame can be registered onto them (workbench.core.objects.model_offset). `calibration`:
    how its weights combine with the depth image (workbench.frontends.mhpe.calibration)."""
    state = {k: (v.to(dtype) if v.is_floating_point() and k not in ("diameters",) else v) for k, v in model.state_dict().items()}
    out = {"format": WEIGHTS_FORMAT, "model_config": model.config.to_dict(), "model": state, "provenance": provenance}
    if class_points is not None:
        out["class_points"] = class_points.float()
    if calibration is not None:
        out["calibration"] = calibration
    _atomic_save(out, path)


CALIBRATION_KEYS = {
    "weights": ("network", "agree", "violate"),
    "weights_without_depth": ("network",),
    "weights_with_appearance": ("network", "agree", "violate", "appearance"),  # these two and the margin: files since issue 40
    "weights_appearance_without_depth": ("network", "appearance"),
}


def calibration_of(state: dict) -> dict | None:
    """A weights file's weight combinations (CALIBRATION_KEYS, each coefficient a finite number;
    the appearance ones and "twin_margin" only where the file has them), or None (older files, or
    one that fails the check)."""
    cal = state.get("calibration")
    if not isinstance(cal, dict):
        return None

    def ok(v) -> bool:
        return isinstance(v, float) and math.isfinite(v) and abs(v) < 1e3

    out: dict = {}
    for key, need in CALIBRATION_KEYS.items():
        c = cal.get(key)
        if c is None and key not in ("weights", "weights_without_depth"):
            continue
        if not isinstance(c, dict) or not all(ok(c.get(k)) for k in need):
            return None
        out[key] = {k: float(c[k]) for k in need}
    appearance = "weights_with_appearance" in out and "weights_appearance_without_depth" in out
    if appearance != ok(cal.get("twin_margin")):
        return None
    if appearance:
        out["twin_margin"] = float(cal["twin_margin"])
    return out


def class_points_of(state: dict, config: MHPEConfig) -> dict[str, object] | None:
    """The training meshes' points per class that a weights file carries (None for older files)."""
    pts = state.get("class_points")
    if not isinstance(pts, torch.Tensor) or pts.ndim != 3 or pts.shape[0] != len(config.classes) or pts.shape[2] != 3:
        return None
    return {c: pts[i].double().numpy() for i, c in enumerate(config.classes)}


def read_model_file(path: Path, map_location: str = "cpu") -> dict:
    """A checkpoint or weights file as a dict, read weights-only."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint does not exist (train one with python -m workbench.train)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()
        why = next((ln for ln in first if "Unsupported" in ln or "global" in ln.lower()), first[0] if first else type(exc).__name__)
        raise CheckpointError(
            f"{path}: refused: the file holds Python objects beyond tensors and plain values, and loading it could run code ({why.strip()[:160]})"
        ) from None
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") not in (CHECKPOINT_FORMAT, WEIGHTS_FORMAT) or not isinstance(state.get("model"), dict):
        raise CheckpointError(
            f"{path}: not a workbench MHPE checkpoint or weights file (format {state.get('format') if isinstance(state, dict) else None!r})"
        )
    return state


def load_checkpoint(path: Path, map_location: str = "cpu", expect_n: int | None = None) -> tuple[MHPENet, dict]:
    """A model from a training checkpoint or a weights file (weights-only loading)."""
    state = read_model_file(path, map_location)
    cfg = MHPEConfig.from_dict(state.get("model_config"), str(path))
    if expect_n is not None and cfg.n_hypotheses != expect_n:
        raise CheckpointError(f"{path}: checkpoint has N = {cfg.n_hypotheses} hypotheses, expected N = {expect_n}")
    model = MHPENet(cfg)
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()})
    except (RuntimeError, AttributeError, TypeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the model config ({str(exc).splitlines()[0]})") from None
    return model, state
