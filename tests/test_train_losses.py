"""CasP training losses on cases with a known answer."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from casp_hloc.train.losses import (casp_loss, coarse_nll, fine_nll, grid_index, log_dual_softmax,
                                    subpixel_l2, subpixel_l2_all, warped_grid)
from casp_hloc.train.supervision import FINE_GRID
from casp_hloc.train.trainer import default_conf, lr_at


def test_dual_softmax_matches_definition():
    g = torch.Generator().manual_seed(0)
    sim = torch.randn(2, 5, 7, generator=g)
    ref = torch.softmax(sim / 0.1, -1) * torch.softmax(sim / 0.1, -2)
    torch.testing.assert_close(log_dual_softmax(sim, 0.1).exp(), ref)


def test_coarse_nll_known_values():
    # uniform similarity: every dual-softmax entry is 1/L1 * 1/L0
    sim = torch.zeros(1, 4, 5)
    gt = torch.tensor([[0, 0], [1, 3], [2, 4]])
    assert coarse_nll(sim, gt, 0.1).item() == pytest.approx(math.log(4) + math.log(5), abs=1e-5)
    # a perfectly separated diagonal gives ~0; the wrong entries give a huge loss
    sim = torch.eye(4)[None] * 10
    assert coarse_nll(sim, torch.tensor([[0, 0, 0], [0, 1, 2], [0, 1, 2]]), 0.1).item() < 1e-6
    assert coarse_nll(sim, torch.tensor([[0], [0], [1]]), 0.1).item() > 100
    # empty ground truth: zero, still differentiable
    s = torch.zeros(1, 3, 3, requires_grad=True)
    loss = coarse_nll(s, torch.zeros(3, 0, dtype=torch.long), 0.1)
    loss.backward()
    assert loss.item() == 0 and s.grad is not None


def test_fine_nll_and_grid_index():
    sim = torch.zeros(2, 64, 64)
    target = torch.full((2, 64), -1)
    target[0, 5] = 7
    target[1, 0] = 63
    assert fine_nll(sim, target).item() == pytest.approx(2 * math.log(64), abs=1e-5)
    assert fine_nll(sim, torch.full((2, 64), -1)).item() == 0
    g = torch.from_numpy(FINE_GRID).float()
    torch.testing.assert_close(grid_index(g), torch.arange(64))


def test_subpixel_l2_known_value():
    warp = torch.zeros(2, 64, 2)
    target = torch.zeros(2, 64, dtype=torch.long)
    warp[0, 0] = torch.tensor([10.0, 10.0])  # grid index 0 = bias (-3.5, -3.5)
    warp[1, 63] = torch.tensor([0.0, 0.0])   # grid index 63 = bias (3.5, 3.5)
    biases0 = torch.tensor([[-3.5, -3.5], [3.5, 3.5]])
    points1 = torch.tensor([[13.0, 14.0], [0.0, 1.0]], requires_grad=True)
    loss = subpixel_l2(points1, biases0, warp, target, max_err=8.0)
    assert loss.item() == pytest.approx((5.0 + 1.0) / 2)
    loss.backward()
    torch.testing.assert_close(points1.grad, torch.tensor([[0.3, 0.4], [0.0, 0.5]]))
    target[1, 63] = -1  # invalid ground truth is ignored
    assert subpixel_l2(points1, biases0, warp, target).item() == pytest.approx(5.0)
    assert subpixel_l2(points1[:0], biases0[:0], warp[:0], target[:0]).item() == 0


def test_subpixel_l2_all_grid_points_known_value():
    # identity window homography: grid point g of image 0 lands at coarse1 + g in image 1
    H = torch.eye(3).repeat(2, 1, 1).requires_grad_()
    coarse1 = torch.tensor([[16.0, 24.0], [40.0, 8.0]])
    g = torch.as_tensor(FINE_GRID, dtype=torch.float32)
    torch.testing.assert_close(warped_grid(H, coarse1), coarse1[:, None] + g[None])
    warp = coarse1[:, None] + g[None] + torch.tensor([0.3, 0.4])  # GT 0.5 px away everywhere
    target = torch.zeros(2, 64, dtype=torch.long)
    target[1] = -1                                                  # second match: no GT
    loss = subpixel_l2_all(H, coarse1, warp, target)
    assert loss.item() == pytest.approx(0.5, rel=1e-5)
    loss.backward()
    assert H.grad[0].abs().sum() > 0 and H.grad[1].abs().sum() == 0
    # a translation of the window by (0.15, 0.2) half-res px moves every point by (0.3, 0.4): zero loss
    T = torch.eye(3).repeat(2, 1, 1)
    T[:, 0, 2], T[:, 1, 2] = 0.15, 0.2
    assert subpixel_l2_all(T, coarse1, warp, target).item() == pytest.approx(0.0, abs=1e-5)
    assert subpixel_l2_all(H[:0], coarse1[:0], warp[:0], target[:0]).item() == 0


def test_warped_grid_is_the_models_refined_point():
    """At the selected pixel-level point, the all-points loss sees exactly the model's points1."""
    from casp_hloc.models.casp import CasP, casp_config

    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).eval()
    img = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        out = model({"image0": img, "image1": torch.roll(img, 3, dims=3)})
    assert len(out["points1"]) > 0
    a = grid_index(out["fine_cls_biases0"])
    pred = warped_grid(out["fine_reg_homography"], out["points1_coarse"])
    torch.testing.assert_close(pred[torch.arange(len(a)), a], out["points1"], atol=1e-4, rtol=0)


def test_total_loss_uses_paper_weights():
    torch.manual_seed(0)
    out = {"sim16": torch.randn(1, 4, 4), "feat8_0": torch.randn(1, 16, 8), "feat8_1": torch.randn(1, 16, 8),
           "fine_cls_sim": torch.randn(3, 64, 64), "points1": torch.randn(3, 2) + 20,
           "fine_cls_biases0": torch.full((3, 2), -3.5), "fine_reg_homography": torch.eye(3).repeat(3, 1, 1),
           "points1_coarse": torch.full((3, 2), 16.0)}
    spv = {"gt16": torch.tensor([[0, 0], [1, 2], [1, 3]]), "gt8": torch.tensor([[0], [5], [6]]),
           "fine_target": torch.randint(0, 64, (3, 64)), "fine_warp": torch.full((3, 64, 2), 20.0)}
    total, logs = casp_loss(out, spv)
    expect = 0.5 * logs["l16"] + 0.5 * logs["l8"] + 0.25 * logs["lf"] + 1.0 * logs["lsub"]
    assert total.item() == pytest.approx(expect, rel=1e-6)
    sim8 = out["feat8_0"][0] @ out["feat8_1"][0].T / 8
    assert logs["l8"] == pytest.approx(-log_dual_softmax(sim8[None], 0.1)[0, 5, 6].item(), rel=1e-5)
    with pytest.raises(ValueError, match="spv_coarse_indices"):
        casp_loss(out | {"fine_cls_sim": torch.randn(2, 64, 64)}, spv)
    _, sel = casp_loss(out, spv, {"sub_points": "selected"})
    assert sel["lsub"] == pytest.approx(subpixel_l2(out["points1"], out["fine_cls_biases0"], spv["fine_warp"],
                                                    spv["fine_target"]).item())
    assert logs["lsub"] == pytest.approx(subpixel_l2_all(out["fine_reg_homography"], out["points1_coarse"],
                                                         spv["fine_warp"], spv["fine_target"]).item())
    with pytest.raises(ValueError, match="sub_points"):
        casp_loss(out, spv, {"sub_points": "some"})


def test_lr_schedule():
    conf = default_conf | {"lr": 1e-3, "warmup_steps": 10, "max_steps": 110, "min_lr_ratio": 0.1}
    assert lr_at(0, conf) == pytest.approx(1e-4)
    assert lr_at(9, conf) == pytest.approx(1e-3)
    assert lr_at(60, conf) == pytest.approx(0.55e-3)
    assert lr_at(110, conf) == pytest.approx(1e-4)
    assert np.all(np.diff([lr_at(s, conf) for s in range(10, 111)]) <= 1e-15)
