"""Winner-takes-all ADD loss (paper Eq. 2): per object only the best of the N hypotheses is penalised."""

from __future__ import annotations

import torch

from workbench.frontends.mhpe.model import quat_to_rotmat


def hypothesis_errors(
    q: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, points: torch.Tensor, symmetric: torch.Tensor | None = None
) -> torch.Tensor:
    """ADD (or ADD-S where `symmetric`) of every hypothesis: (R, N).

    q (R, N, 4), t (R, N, 3); R_gt (R, 3, 3), t_gt (R, 3); points (R, P, 3) model points of each object.
    """
    R_pred = quat_to_rotmat(q)
    pred = torch.einsum("rnij,rpj->rnpi", R_pred, points) + t[:, :, None, :]
    gt = torch.einsum("rij,rpj->rpi", R_gt, points) + t_gt[:, None, :]
    err = (pred - gt[:, None]).norm(dim=-1).mean(dim=-1)
    if symmetric is not None and bool(symmetric.any()):
        idx = symmetric.nonzero(as_tuple=True)[0]
        p = pred[idx]  # (S, N, P, 3)
        g = gt[idx]
        d = torch.cdist(g[:, None].expand(-1, p.shape[1], -1, -1).reshape(-1, g.shape[1], 3), p.reshape(-1, p.shape[2], 3))
        adds = d.min(dim=-1).values.mean(dim=-1).view(len(idx), -1)
        err = err.clone()
        err[idx] = adds
    return err


def wta_loss(
    q, t, R_gt, t_gt, points, symmetric=None, relax: float = 0.0, scale: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, winner index (R,), errors (R, N) in metres). relax > 0 gives the losers that share
    of the gradient (relaxed WTA, beyond the paper; 0 = the paper's pure WTA). scale (R,):
    divide each object's errors by it (e.g. its diameter, so small and large objects weigh alike)."""
    err = hypothesis_errors(q, t, R_gt, t_gt, points, symmetric)
    e = err / scale[:, None] if scale is not None else err
    winner = e.detach().argmin(dim=1)
    loss = e.gather(1, winner[:, None]).squeeze(1).mean()
    if relax > 0 and e.shape[1] > 1:
        loss = (1 - relax) * loss + relax * e.mean()
    return loss, winner, err


def weight_loss(logits: torch.Tensor, winner: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the weight branch towards the winner-takes-all winner."""
    return torch.nn.functional.cross_entropy(logits.float(), winner)


def soft_weight_loss(logits: torch.Tensor, errors: torch.Tensor, temperature: float) -> torch.Tensor:
    """Cross-entropy towards softmax(-error / temperature): a hypothesis nearly as good as the
    winner gets nearly as much weight (the winner alone, as `weight_loss` asks, makes the weights
    overconfident where two hypotheses are equally good: symmetric objects)."""
    target = torch.softmax(-errors.detach().float() / temperature, dim=1)
    return -(target * torch.log_softmax(logits.float(), dim=1)).sum(dim=1).mean()
