"""MHPE inference speed at 640x480 with 5 boxes on this CPU: the full model (N = 5 heads) vs the
bare ResNet-34 trunk in the same run, fp32 and faster modes (inference mode, channels-last, bf16
autocast, torch.compile), each checked against fp32 outputs.

    .venv/bin/python benchmarks/mhpe_speed.py [--repeats 15] [--compile]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
    fn()
    fn()  # warm-up
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def main() -> None:
    import torch

    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--compile", action="store_true", help="also try torch.compile (slow to compile)")
    args = ap.parse_args()
    print(f"machine: {machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    torch.manual_seed(0)
    img = torch.rand(1, 3, 480, 640)
    boxes = torch.tensor([[50, 60, 200, 220], [300, 100, 420, 300], [450, 200, 620, 400], [100, 300, 260, 470], [250, 20, 330, 120]], dtype=torch.float32)
    bidx = torch.zeros(5, dtype=torch.long)
    cls = torch.arange(5)
    K = torch.tensor([[525.0, 525.0, 319.5, 239.5]] * 5)
    rows = []
    for scale in (1.0, 0.5):
        net = MHPENet(MHPEConfig(5, ["a", "b", "c", "d", "e"], [1.0] * 5, image_scale=scale)).eval()
        with torch.inference_mode():
            q_ref, t_ref = net(img, boxes, bidx, cls, K)

        def full(m=net, x=img):
            with torch.inference_mode():
                return m(x, boxes, bidx, cls, K)

        def trunk(m=net, x=img):
            with torch.inference_mode():
                return m.features(x)

        def no_grad_full(m=net):
            with torch.no_grad():
                return m(img, boxes, bidx, cls, K)

        t_full = median_seconds(full, args.repeats)
        t_trunk = median_seconds(trunk, args.repeats)
        t_ng = median_seconds(no_grad_full, args.repeats)
        rows.append((scale, "fp32 no_grad", t_ng, None))
        rows.append((scale, "fp32 inference_mode", t_full, None))
        print(f"input scale {scale}: full model {1 / t_full:.2f} fps, bare trunk {1 / t_trunk:.2f} fps, heads + RoI Align cost {100 * (t_full / t_trunk - 1):.1f} % over the trunk")
        cl = MHPENet(MHPEConfig(5, ["a", "b", "c", "d", "e"], [1.0] * 5, image_scale=scale)).eval()
        cl.load_state_dict(net.state_dict())
        cl = cl.to(memory_format=torch.channels_last)
        img_cl = img.contiguous(memory_format=torch.channels_last)

        def channels_last(m=cl):
            with torch.inference_mode():
                return m(img_cl, boxes, bidx, cls, K)

        def bf16(m=net):
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
                return m(img, boxes, bidx, cls, K)

        def bf16_cl(m=cl):
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
                return m(img_cl, boxes, bidx, cls, K)

        modes = [("fp32 channels-last", channels_last), ("bf16 autocast", bf16), ("bf16 autocast + channels-last", bf16_cl)]
        if args.compile:
            comp = torch.compile(net)

            def compiled(m=comp):
                with torch.inference_mode():
                    return m(img, boxes, bidx, cls, K)

            modes.append(("fp32 torch.compile", compiled))
        for name, fn in modes:
            try:
                t = median_seconds(fn, args.repeats)
                q, tr = fn()
                dq = float((q.float() - q_ref).abs().max())
                dt = float(((tr.float() - t_ref).norm(dim=-1) / t_ref.norm(dim=-1)).max())
                rows.append((scale, name, t, (dq, dt)))
            except Exception as exc:  # a mode this CPU or build lacks
                print(f"  {name}: not available ({type(exc).__name__}: {str(exc)[:80]})")
    print(f"\n{'scale':>6} {'mode':<32}{'fps':>8}{'max |dq|':>10}{'max rel dt':>12}")
    for scale, name, t, err in rows:
        e = f"{err[0]:>10.4f}{err[1]:>12.4f}" if err else f"{'(ref)':>10}{'':>12}"
        print(f"{scale:>6} {name:<32}{1 / t:>8.2f}{e}")


if __name__ == "__main__":
    main()
