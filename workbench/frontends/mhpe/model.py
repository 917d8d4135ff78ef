"""MHPE: multi-hypothesis pose estimation network (Fu et al., IROS 2021).

ResNet-34 without its average pooling and classifier -> RoI Align over the frame's boxes ->
MLP 512-512 shared, then a rotation branch (256 -> 4N) and a translation branch (256 -> 3N).
Rotation outputs are (w, x, y, z) per hypothesis with Softplus on w (w >= 0), then normalised.

Translation from a RoI crop alone is ill-posed: the crop hides where in the image the box was
and how large it was. The head therefore also gets the box's normalised geometry (centre and
size over image size, and focal length over image size) and the class (one-hot), and its three
translation outputs per hypothesis are decoded in a scale-free way: the projected centre as an
offset from the box centre in box units, and the depth as a log-factor on the depth at which an
object of the class's diameter would fill the box (z_ref = f * diameter / box size).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torchvision.ops import roi_align

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class MHPEConfig:
    n_hypotheses: int = 5
    classes: list[str] = field(default_factory=list)
    diameters: list[float] = field(default_factory=list)  # metres, per class (translation decoding)
    roi_size: int = 7
    image_scale: float = 1.0  # images are resized by this before the trunk (speed)

    def to_dict(self) -> dict:
        return asdict(self)


class PretrainedWeightsMissing(RuntimeError):
    pass


def resnet34_trunk(pretrained: bool) -> nn.Sequential:
    weights = None
    if pretrained:
        weights = torchvision.models.ResNet34_Weights.IMAGENET1K_V1
        cache = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
        if not cache.is_file():
            raise PretrainedWeightsMissing(
                f"--pretrained needs torchvision's ImageNet ResNet-34 weights at {cache}, and nothing can be "
                "downloaded here: copy resnet34-b627a593.pth there from a machine with internet, or train "
                "without --pretrained (random initialisation)"
            )
    net = torchvision.models.resnet34(weights=weights)
    return nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4)


class MHPENet(nn.Module):
    STRIDE = 32

    def __init__(self, config: MHPEConfig, pretrained: bool = False):
        super().__init__()
        self.config = config
        n, k = config.n_hypotheses, len(config.classes)
        self.trunk = resnet34_trunk(pretrained)
        geo = 6 + k  # box centre (2), size (2), focal / image size (2), class one-hot
        self.shared = nn.Sequential(nn.Linear(512 * config.roi_size**2 + geo, 512), nn.ReLU(inplace=True), nn.Linear(512, 512), nn.ReLU(inplace=True))
        self.rot = nn.Sequential(nn.Linear(512, 256), nn.ReLU(inplace=True), nn.Linear(256, 4 * n))
        self.trans = nn.Sequential(nn.Linear(512, 256), nn.ReLU(inplace=True), nn.Linear(256, 3 * n))
        # The translation branch starts at the prior (box centre, depth z_ref): zero last layer.
        nn.init.zeros_(self.trans[-1].weight)
        nn.init.zeros_(self.trans[-1].bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.register_buffer("diameters", torch.tensor(config.diameters or [1.0] * k, dtype=torch.float32))

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) float in [0, 1]."""
        x = (images - self.mean) / self.std
        if self.config.image_scale != 1.0:
            x = F.interpolate(x, scale_factor=self.config.image_scale, mode="bilinear", align_corners=False)
        return self.trunk(x)

    def forward(self, images: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor, class_index: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All boxes of a batch in one pass.

        boxes (R, 4) x1 y1 x2 y2 in pixels of the original images; batch_index (R,) image of each
        box; class_index (R,); K (R, 4) fx fy cx cy of each box's image.
        Returns unit quaternions (R, N, 4) (w >= 0) and translations (R, N, 3), camera frame, metres.
        """
        H, W = images.shape[-2:]
        feat = self.features(images)
        scale = self.config.image_scale / self.STRIDE
        rois = torch.cat([batch_index.to(boxes.dtype)[:, None], boxes], dim=1)
        pooled = roi_align(feat, rois, output_size=self.config.roi_size, spatial_scale=scale, sampling_ratio=2, aligned=True)
        wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
        centre = (boxes[:, :2] + boxes[:, 2:]) / 2
        size = torch.tensor([W, H], dtype=boxes.dtype, device=boxes.device)
        onehot = F.one_hot(class_index, len(self.config.classes)).to(boxes.dtype)
        geo = torch.cat([centre / size, wh / size, K[:, :2] / size, onehot], dim=1)
        h = self.shared(torch.cat([pooled.flatten(1), geo], dim=1))
        n = self.config.n_hypotheses
        q = self.rot(h).view(-1, n, 4)
        q = torch.cat([F.softplus(q[..., :1]), q[..., 1:]], dim=-1)
        q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        d = self.trans(h).view(-1, n, 3)
        u = centre[:, None, 0] + wh[:, None, 0] * d[..., 0]
        v = centre[:, None, 1] + wh[:, None, 1] * d[..., 1]
        z_ref = K[:, None, 0] * self.diameters[class_index][:, None] / wh.max(dim=1).values[:, None]
        z = z_ref * torch.exp(4.0 * torch.tanh(d[..., 2] / 4.0))  # a soft bound: a hard clamp stops the gradient
        x = (u - K[:, None, 2]) * z / K[:, None, 0]
        y = (v - K[:, None, 3]) * z / K[:, None, 1]
        return q, torch.stack([x, y, z], dim=-1)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).view(*q.shape[:-1], 3, 3)  # fmt: skip


def save_checkpoint(path: Path, model: MHPENet, optimizer=None, scheduler=None, epoch: int = 0, train_config: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": "workbench-mhpe-1",
        "model_config": model.config.to_dict(),
        "model": model.state_dict(),
        "epoch": epoch,
        "train_config": train_config or {},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # a crash mid-save never leaves a half-written checkpoint


class CheckpointError(ValueError):
    pass


def load_checkpoint(path: Path, map_location: str = "cpu", expect_n: int | None = None) -> tuple[MHPENet, dict]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint does not exist (train one with python -m workbench.train)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != "workbench-mhpe-1":
        raise CheckpointError(f"{path}: not a workbench MHPE checkpoint")
    cfg = MHPEConfig(**state["model_config"])
    if expect_n is not None and cfg.n_hypotheses != expect_n:
        raise CheckpointError(f"{path}: checkpoint has N = {cfg.n_hypotheses} hypotheses, expected N = {expect_n}")
    model = MHPENet(cfg)
    model.load_state_dict(state["model"])
    return model, state
