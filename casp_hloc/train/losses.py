"""CasP training losses (paper Sec. 3.5): coarse NLL on dual-softmax at 1/16 (one-to-many GT) and
1/8 (one-to-one GT), pixel-level NLL on the fine dual-softmax and the sub-pixel l2 loss.

Total: ``L = w16 * L16 + w8 * L8 + wf * Lf + wsub * Lsub`` with the paper's weights
(0.5, 0.5, 0.25, 1.0). Lsub is by default taken at all 64 image-0 fine grid points of a match
(``sub_points="all"``, as EfficientLoFTR's fine loss over all pixel-level GT) rather than only at
the point the pixel-level stage selected (``"selected"``). Sub-pixel distances are in network-input pixels (centres at integers).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .supervision import FINE_GRID

loss_defaults = {
    "temperature": 0.1,  # dual-softmax temperature of both coarse stages
    "w16": 0.5,
    "w8": 0.5,
    "wf": 0.25,
    "wsub": 1.0,
    "sub_max": 8.0,  # sub-pixel errors are clipped (robustness to a wrong pixel-level pick)
    "sub_points": "all",  # Lsub at "all" 64 image-0 grid points warped by the regressed window
                          # homography, or only at the "selected" pixel-level point (what inference uses)
}


def log_dual_softmax(sim: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """log(softmax(sim/t, dim=-1) * softmax(sim/t, dim=-2)), computed stably in float32."""
    s = sim.float() / temperature
    return F.log_softmax(s, dim=-1) + F.log_softmax(s, dim=-2)


def coarse_nll(sim: torch.Tensor, gt: torch.Tensor, temperature: float) -> torch.Tensor:
    """Mean negative log-likelihood of the dual-softmax confidences at the GT ``(b, i, j)``
    (3, K) entries of a (N, L0, L1) similarity; 0 (with gradient graph) when K = 0."""
    if gt.shape[1] == 0:
        return sim.sum() * 0.0
    logp = log_dual_softmax(sim, temperature)
    return -logp[gt[0], gt[1], gt[2]].mean()


def fine_nll(fine_sim: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Pixel-level loss: NLL of the (temperature-free) dual-softmax of the (M, 64, 64) fine
    similarity at the GT grid pairs (row a, column target[m, a]) wherever target >= 0."""
    valid = target >= 0
    if fine_sim.shape[0] == 0 or not bool(valid.any()):
        return fine_sim.sum() * 0.0
    logp = log_dual_softmax(fine_sim, 1.0)
    m, a = torch.nonzero(valid, as_tuple=True)
    return -logp[m, a, target[m, a]].mean()


def grid_index(bias: torch.Tensor) -> torch.Tensor:
    """Fine grid offsets (M, 2) in {-3.5..3.5} -> row-major 8x8 index."""
    g = torch.round(bias.float() + 3.5).long().clamp(0, 7)
    return g[:, 1] * 8 + g[:, 0]


def subpixel_l2(points1: torch.Tensor, biases0: torch.Tensor, warp: torch.Tensor, target: torch.Tensor,
                max_err: float = 8.0) -> torch.Tensor:
    """Mean l2 distance between the refined image-1 points and the GT warp of the pixel-level
    image-0 points (``coarse0 + bias0``, looked up in the precomputed (M, 64, 2) warp)."""
    if points1.shape[0] == 0:
        return points1.sum() * 0.0
    a = grid_index(biases0)
    idx = torch.arange(points1.shape[0], device=points1.device)
    gt = warp[idx, a].to(points1.device)
    valid = target[idx, a] >= 0
    if not bool(valid.any()):
        return points1.sum() * 0.0
    err = torch.linalg.norm(points1.float()[valid] - gt[valid].float(), dim=-1)
    return err.clamp(max=max_err).mean()


def subpixel_l2_all(homography: torch.Tensor, coarse1: torch.Tensor, warp: torch.Tensor,
                    target: torch.Tensor, max_err: float = 8.0) -> torch.Tensor:
    """Mean l2 distance, over every image-0 fine grid point with a target, between its image-1
    position under the regressed window homography and its GT warp.

    The model refines a point the same way (``points1 = coarse1 + 2 H p0 - 4``, ``p0`` in
    half-resolution window units: ``2 + g / 2`` for the grid offset ``g``), so this supervises the
    (M, 3, 3) ``homography`` at 64 points per match instead of one."""
    valid = target >= 0
    if homography.shape[0] == 0 or not bool(valid.any()):
        return homography.sum() * 0.0
    pred = warped_grid(homography, coarse1)
    err = torch.linalg.norm(pred[valid] - warp.to(pred.device)[valid].float(), dim=-1)
    return err.clamp(max=max_err).mean()


def warped_grid(homography: torch.Tensor, coarse1: torch.Tensor) -> torch.Tensor:
    """(M, 64, 2) image-1 positions of the 64 image-0 fine grid points under the (M, 3, 3) window
    homographies, for 1/8 image-1 token centres ``coarse1`` (M, 2), full-resolution pixels."""
    g = torch.as_tensor(FINE_GRID, dtype=torch.float32, device=homography.device)
    p0 = torch.cat([2 + g / 2, torch.ones_like(g[:, :1])], dim=-1)            # (64, 3)
    q = torch.einsum("mij,pj->mpi", homography.float(), p0)
    q = q[..., :2] / (q[..., 2:] + 1e-8)
    return coarse1.float()[:, None] + 2 * q - 4


def casp_loss(out: dict, spv: dict, conf: dict | None = None) -> tuple[torch.Tensor, dict]:
    """Total loss and a dict of float terms from the model's training outputs and :func:`build`
    supervision (see ``casp_hloc.train.supervision``)."""
    from ..conf import merge

    c = merge(loss_defaults, conf or {})
    dev = out["sim16"].device
    gt8, gt16 = spv["gt8"].to(dev), spv["gt16"].to(dev)
    l16 = coarse_nll(out["sim16"], gt16, c["temperature"])
    f0, f1 = out["feat8_0"], out["feat8_1"]
    sim8 = torch.einsum("nlc,nsc->nls", f0.float(), f1.float()) / f0.shape[-1]
    l8 = coarse_nll(sim8, gt8, c["temperature"])
    target = spv["fine_target"].to(dev)
    warp = spv["fine_warp"].to(dev)
    fine_sim = out["fine_cls_sim"]
    if fine_sim.shape[0] != target.shape[0]:
        raise ValueError(f"Fine stage has {fine_sim.shape[0]} matches but supervision has {target.shape[0]}: "
                         "the model must use spv_coarse_indices in training mode")
    lf = fine_nll(fine_sim, target)
    if c["sub_points"] == "all":
        lsub = subpixel_l2_all(out["fine_reg_homography"], out["points1_coarse"], warp, target, c["sub_max"])
    elif c["sub_points"] == "selected":
        lsub = subpixel_l2(out["points1"], out["fine_cls_biases0"], warp, target, c["sub_max"])
    else:
        raise ValueError(f"loss sub_points must be 'all' or 'selected', not {c['sub_points']!r}")
    total = c["w16"] * l16 + c["w8"] * l8 + c["wf"] * lf + c["wsub"] * lsub
    with torch.no_grad():
        logs = {"loss": float(total), "l16": float(l16), "l8": float(l8), "lf": float(lf), "lsub": float(lsub),
                "n_gt8": int(gt8.shape[1]), "n_fine": int(target.shape[0])}
        if gt8.shape[1]:  # accuracy of the 1/8 argmax at the GT (a readable progress number)
            pred = sim8[gt8[0], gt8[1]].argmax(-1)
            logs["acc8"] = float((pred == gt8[2]).float().mean())
    return total, logs
