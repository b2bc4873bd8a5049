"""CasP model and matcher API on random weights (fast, no ../shared)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from casp_hloc.matchers import CasPMatcher
from casp_hloc.models.casp import CasP, casp_config
from casp_hloc.models.casp.coarse_matching import inject_ground_truth, patchify, unpatchify
from casp_hloc.weights import DEFAULT_WEIGHTS, OFFICIAL_TRAIN_SIZE, WEIGHTS, resolve_weights
from conftest import textured_image


@pytest.fixture(scope="module")
def matcher():
    return CasPMatcher("random", resize_max=256, threshold=0.0)


def test_output_contract_on_odd_sizes(matcher):
    img0 = textured_image(313, 471, seed=1)
    img1 = textured_image(471, 313, seed=2)
    out = matcher.match(img0, img1)
    n = len(out["scores"])
    assert n > 0
    assert out["keypoints0"].shape == (n, 2) and out["keypoints0"].dtype == np.float32
    assert out["keypoints1"].shape == (n, 2) and out["keypoints1"].dtype == np.float32
    assert out["scores"].shape == (n,) and out["scores"].dtype == np.float32
    # inside the original images (hloc convention: [-0.5, W-0.5])
    for kp, (h, w) in ((out["keypoints0"], img0.shape), (out["keypoints1"], img1.shape)):
        assert (kp[:, 0] >= -0.5).all() and (kp[:, 0] <= w - 0.5).all()
        assert (kp[:, 1] >= -0.5).all() and (kp[:, 1] <= h - 0.5).all()


def test_keypoints0_follow_the_resize_rule(matcher):
    """keypoints0 lie on the half-integer lattice of the resized image, mapped back with
    (x + 0.5) * s - 0.5 per axis (resized 471x313 -> 256x160 at resize_max 256)."""
    img0 = textured_image(313, 471, seed=3)
    out = matcher.match(img0, textured_image(313, 471, seed=4))
    s = np.array([471 / 256, 313 / 160])
    resized = (out["keypoints0"] + 0.5) / s - 0.5
    np.testing.assert_allclose(resized - np.floor(resized), 0.5, atol=1e-3)


def test_colour_equals_gray(matcher):
    rgb = textured_image(200, 300, seed=5, color=True)
    import cv2

    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    other = textured_image(200, 300, seed=6)
    a, b = matcher.match(rgb, other), matcher.match(gray, other)
    np.testing.assert_array_equal(a["keypoints0"], b["keypoints0"])
    np.testing.assert_array_equal(a["scores"], b["scores"])
    f = matcher.match(gray.astype(np.float32) / 255.0, other)  # float input in [0, 1]
    np.testing.assert_allclose(f["scores"], a["scores"], atol=1e-6)


def test_zero_matches_gives_empty_arrays():
    m = CasPMatcher("random", resize_max=192, threshold=2.0)
    out = m.match(textured_image(192, 192, seed=7), textured_image(192, 192, seed=8))
    assert out["keypoints0"].shape == (0, 2) and out["keypoints1"].shape == (0, 2)
    assert out["scores"].shape == (0,)
    model = m.model
    with torch.no_grad():
        raw = model({"image0": torch.rand(1, 1, 128, 160), "image1": torch.rand(1, 1, 128, 160)})
    assert raw["points0"].shape == (0, 2) and raw["coarse_indices"].shape == (3, 0)
    assert raw["coarse_indices"].dtype == torch.int64


def test_batch_equals_single(matcher):
    """Batched pairs give the single-pair results up to float rounding (which can flip a rare
    near-tied argmax: allow 3% of the matches to differ, identical otherwise)."""
    pairs = [(textured_image(192, 256, seed=s), textured_image(192, 256, seed=s + 10))
             for s in range(3)]
    batched = matcher.match_many(pairs)
    for pair, res in zip(pairs, batched):
        single = matcher.match(*pair)
        a = {tuple(k): i for i, k in enumerate(single["keypoints0"].tolist())}
        b = {tuple(k): i for i, k in enumerate(res["keypoints0"].tolist())}
        common = sorted(set(a) & set(b))
        assert len(common) >= 0.97 * max(len(a), len(b)) > 0
        ia, ib = [a[k] for k in common], [b[k] for k in common]
        close = np.abs(single["keypoints1"][ia] - res["keypoints1"][ib]).max(-1) < 1e-2
        assert close.mean() >= 0.95
        np.testing.assert_allclose(single["scores"][ia], res["scores"][ib], atol=1e-4)


def test_strict_load_of_saved_state_dict(tmp_path):
    model = CasPMatcher("random", seed=3).model
    path = tmp_path / "w.pth"
    torch.save(model.state_dict(), path)
    other = CasP(casp_config("casp_lite"))
    other.load_state_dict(torch.load(path))                     # strict
    for k, v in model.state_dict().items():
        assert torch.equal(v, other.state_dict()[k])
    torch.save({"state_dict": {"net." + k: v for k, v in model.state_dict().items()}}, path)
    other2 = CasP(casp_config("casp_lite"))
    other2.load_state_dict(torch.load(path))                    # net. prefix + wrapper
    bad = dict(model.state_dict())
    bad.pop("fine_reg_matching.update_block_4.cnn.layer10.3.bias")
    with pytest.raises(RuntimeError, match="Missing key"):
        CasP(casp_config("casp_lite")).load_state_dict(bad)
    full = CasP(casp_config("casp_full"))
    with pytest.raises(RuntimeError, match="size mismatch"):
        full.load_state_dict(model.state_dict())
    # the matcher infers full vs lite from a path; an official-format file keeps the official
    # positional rule (train_size 832)
    m = CasPMatcher(str(path), resize_max=128)
    assert m.model_name == "casp_lite"
    assert m.conf["train_size"] == OFFICIAL_TRAIN_SIZE == 832
    assert m.model.positional_encoding.train_size == 832 and m.model.config["train_size"] == 832


def test_weights_build_with_the_train_size_they_were_trained_with():
    """The shipped weights (256 x 256 crops) run with train_size 256; the official table entries
    keep 832; an explicit train_size overrides and changes the fingerprint."""
    assert WEIGHTS[DEFAULT_WEIGHTS].train_size == 256
    assert WEIGHTS["casp_outdoor"].train_size == WEIGHTS["casp_minima"].train_size == 832
    try:
        resolve_weights(DEFAULT_WEIGHTS)
    except FileNotFoundError as e:
        pytest.skip(f"no shipped weights: {e}")
    shipped = CasPMatcher(resize_max=256)
    assert shipped.conf["train_size"] == 256
    assert shipped.model.positional_encoding.train_size == 256
    assert shipped.model.config["train_size"] == 256
    other = CasPMatcher(resize_max=256, train_size=832)
    assert other.model.positional_encoding.train_size == 832
    assert other.fingerprint != shipped.fingerprint
    # at 512 px the two rules read different tables (rescaled vs not); at 256 px the same one
    pe = shipped.model.positional_encoding
    assert torch.equal(pe(256, 256), other.model.positional_encoding(256, 256))
    assert not torch.allclose(pe(512, 512), other.model.positional_encoding(512, 512))
    with pytest.raises(ValueError, match="train_size"):
        CasPMatcher("random", train_size=10)


def test_positional_offset_reads_another_window_of_the_table():
    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).eval()
    img = torch.rand(1, 1, 128, 128)
    data = {"image0": img, "image1": img.flip(-1)}
    with torch.inference_mode():
        ref = model(data)
        same = model({**data, "pe_offset0": (0, 0), "pe_offset1": (0, 0)})
        moved = model({**data, "pe_offset0": (3, 5)})
    assert torch.equal(ref["selfcoc_16x0"], same["selfcoc_16x0"])
    assert not torch.allclose(ref["selfcoc_16x0"], moved["selfcoc_16x0"])
    assert torch.equal(ref["selfcoc_16x1"], moved["selfcoc_16x1"])  # image 1 kept its window
    # the window is the table shifted: offset (3, 5) at token (r, c) = table row 3+r, col 5+c
    pe = model.positional_encoding(128, 128)
    win = CasP._pe_window(pe, (128, 16, 16), (3, 5))
    assert torch.equal(win, pe.permute(2, 0, 1)[:128, 3:19, 5:21])
    with pytest.raises(ValueError, match="outside"):
        model({**data, "pe_offset0": (250, 0)})


def test_invalid_sizes_raise():
    model = CasP(casp_config("casp_lite")).eval()
    with pytest.raises(ValueError, match="multiples of 32"):
        model({"image0": torch.rand(1, 1, 100, 128), "image1": torch.rand(1, 1, 128, 128)})
    with pytest.raises(ValueError, match="long side"):
        model({"image0": torch.rand(1, 1, 64, 2080), "image1": torch.rand(1, 1, 128, 128)})
    m = CasPMatcher("random", resize_max=None)
    with pytest.raises(ValueError, match="too small"):
        m.match(np.zeros((40, 300), np.uint8), np.zeros((300, 300), np.uint8))
    with pytest.raises(ValueError, match="too large"):
        m.match(np.zeros((100, 2100), np.uint8), np.zeros((300, 300), np.uint8))


def test_missing_weights_error_explains_route(monkeypatch, tmp_path):
    monkeypatch.setenv("CASP_HLOC_WEIGHTS", str(tmp_path))
    with pytest.raises(FileNotFoundError) as err:
        resolve_weights("casp_outdoor")
    msg = str(err.value)
    assert "CASP_HLOC_WEIGHTS" in msg and "casp_outdoor.pth" in msg and "never downloads" in msg
    with pytest.raises(ValueError, match="Unknown weights"):
        resolve_weights("no_such_weights")
    (tmp_path / "casp_outdoor.pth").write_bytes(b"x")
    assert resolve_weights("casp_outdoor")[0] == tmp_path / "casp_outdoor.pth"


def test_patchify_roundtrip_and_injection():
    x = torch.arange(2 * 3 * 4 * 6, dtype=torch.float32).reshape(2, 3, 4, 6)
    cells = patchify(x)
    assert cells.shape == (2, 6, 4, 3)
    assert torch.equal(unpatchify(cells, 4, 6), x)
    # cell 0 members are (0,0), (0,1), (1,0), (1,1)
    assert cells[0, 0, :, 0].tolist() == [x[0, 0, 0, 0], x[0, 0, 0, 1], x[0, 0, 1, 0], x[0, 0, 1, 1]]
    priors = torch.tensor([[[1, 2, 3], [4, 5, 6]]])
    gt = torch.tensor([[2, 9]])
    injected = inject_ground_truth(priors, gt)
    assert injected.tolist() == [[[2, 1, 3], [9, 4, 5]]]  # GT first, then the best predicted
    assert inject_ground_truth(priors, torch.tensor([[-1, -1]])).tolist() == priors.tolist()
    # one-to-many: every GT destination is in, the weakest predictions leave, no duplicates
    gt = torch.tensor([[[7, 8], [6, 4]]])
    assert inject_ground_truth(priors, gt).tolist() == [[[7, 8, 1], [6, 4, 5]]]
    priors = torch.tensor([[[1, 2, 3, 9]]])
    assert inject_ground_truth(priors, torch.tensor([[[5, 9, 6]]])).tolist() == [[[5, 9, 6, 1]]]
    with pytest.raises(ValueError, match="do not fit"):
        inject_ground_truth(priors, torch.zeros(1, 1, 5, dtype=torch.long))


def test_training_outputs_and_gradients():
    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).train()
    img = torch.rand(1, 1, 128, 128)
    l16 = (128 // 16) ** 2
    data = {"image0": img, "image1": img.flip(-1),
            "spv_prior0to1": torch.zeros(1, l16, dtype=torch.long),
            "spv_prior1to0": torch.zeros(1, l16, dtype=torch.long),
            "spv_coarse_indices": torch.tensor([[0, 0], [100, 120], [110, 130]])}
    out = model(data)
    assert out["sim16"].shape == (1, l16, l16)
    assert out["feat8_0"].shape == (1, 256, 128)
    assert out["fine_cls_sim"].shape == (2, 64, 64)
    assert (out["prior_topk0_to_1"] == 0).any(-1).all()  # GT prior injected everywhere
    loss = out["sim16"].mean() + out["feat8_0"].mean() + out["points1"].sum()
    loss.backward()
    assert model.fine_reg_matching.update_block_4.cnn.layer10[3].weight.grad is not None
    assert model.low_level_encoder.conv.weight.grad is not None


def test_points_keep_subpixel_precision_under_bf16_autocast():
    """Mixed precision must not round the refined points: bf16 has 1-px steps in [256, 512)."""
    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).eval()
    img = torch.rand(1, 1, 320, 448)
    data = {"image0": img, "image1": torch.roll(img, (3, 5), dims=(2, 3))}
    with torch.no_grad():
        ref = model(data)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = model(data)
    assert mixed["points1"].dtype == torch.float32 and mixed["fine_cls_sim"].dtype == torch.float32
    far = ref["points1"][:, 0] >= 256
    assert far.sum() > 10
    assert ((mixed["points1"][:, 0] % 1) != 0).float().mean() > 0.9  # not whole pixels
    # where bf16 kept the same coarse and pixel-level decisions, the points agree to ~0.01 px
    key = lambda o: {tuple(c) + tuple(f): p for c, f, p in zip(o["coarse_indices"].T.tolist(),
                                                               o["fine_cls_indices"][1:].T.tolist(),
                                                               o["points1"].tolist())}
    a, b = key(ref), key(mixed)
    common = sorted(set(a) & set(b))
    assert len(common) >= 10  # random weights: many near-ties flip under bf16
    diff = np.abs(np.array([a[k] for k in common]) - np.array([b[k] for k in common]))
    assert np.median(diff) < 0.1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fp16_cuda_path():
    m32 = CasPMatcher("random", resize_max=320, threshold=0.0, device="cuda", mixed_precision=None)
    m16 = CasPMatcher("random", resize_max=320, threshold=0.0, device="cuda")
    a, b = textured_image(240, 320, seed=1), textured_image(240, 320, seed=2)
    r32, r16 = m32.match(a, b), m16.match(a, b)
    assert r16["keypoints0"].dtype == np.float32
    assert abs(len(r16["scores"]) - len(r32["scores"])) <= 0.2 * len(r32["scores"]) + 5


def test_degenerate_window_homography_falls_back_to_a_translation():
    """A regressed quadrilateral with three collinear corners makes the 8x8 DLT system singular
    (the official code raises and loses the pair): that match gets its mean corner shift as a
    translation, the others are solved as usual, and gradients stay finite."""
    from casp_hloc.models.casp.fine_matching import perspective_from_corners

    src = torch.tensor([[0.0, 0], [4, 0], [0, 4], [4, 4]]).expand(3, 4, 2)
    disp = torch.stack([torch.zeros(4, 2),                                        # identity
                        torch.tensor([[1.0, 1], [-3, 1], [1, -3], [-3, -3]]),     # all corners -> (1, 1)
                        torch.tensor([[0.3, 0.1], [0, 0], [0, 0], [0, 0]])]).requires_grad_(True)
    H = perspective_from_corners(src, src + disp)
    torch.testing.assert_close(H[0], torch.eye(3))
    torch.testing.assert_close(H[1], torch.tensor([[1.0, 0, -1], [0, 1, -1], [0, 0, 1]]))
    q = H[2] @ torch.tensor([0.0, 0.0, 1.0])
    torch.testing.assert_close(q[:2] / q[2], torch.tensor([0.3, 0.1]))      # corner (0,0) -> its target
    H.sum().backward()
    assert torch.isfinite(disp.grad).all()


def _randomize_batchnorm(model: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial BatchNorm statistics and affine parameters (the default init is the identity,
    which would make a RepVGG fusion test blind to the BN folding)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(0.1 * torch.randn(n, generator=g))
                m.running_var.copy_(0.5 + torch.rand(n, generator=g))
                m.weight.copy_(0.5 + torch.rand(n, generator=g))
                m.bias.copy_(0.1 * torch.randn(n, generator=g))


def test_fused_repvgg_equals_unfused():
    """fuse_repvgg() folds the branches: encoder maps agree to float rounding, the coarse
    decisions are the same, the state_dict keeps the training form, .to() follows the fused
    convs, and loading a state_dict returns to the three-branch form."""
    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).eval()
    _randomize_batchnorm(model)
    keys = list(model.state_dict())
    img0 = torch.from_numpy(textured_image(256, 320, seed=11)).float()[None, None] / 255
    img1 = torch.from_numpy(textured_image(256, 320, seed=12)).float()[None, None] / 255
    data = {"image0": img0, "image1": img1}
    with torch.no_grad():
        ref = model(data)
        assert model.fuse_repvgg() is model
        fused = model(data)
    assert list(model.state_dict()) == keys
    for k in ("feat_2x0", "feat_4x0", "feat_8x0", "feat_8x1"):
        scale = ref[k].abs().max()
        assert (fused[k] - ref[k]).abs().max() <= 1e-4 * scale, k
    assert ref["coarse_indices"].shape[1] > 20
    assert torch.equal(fused["coarse_indices"], ref["coarse_indices"])
    blocks = [m for m in model.modules() if type(m).__name__ == "RepVGGBlock"]
    assert all(b.fused is not None for b in blocks)
    model.double()
    assert blocks[0].fused.weight.dtype == torch.float64
    model.float()
    model.load_state_dict(model.state_dict())
    assert all(b.fused is None for b in blocks)
    with torch.no_grad():
        again = model(data)
    assert torch.equal(again["feat_8x0"], ref["feat_8x0"])


def test_matcher_fuse_repvgg_option():
    exact = CasPMatcher("random", resize_max=256, threshold=0.0)
    fused = CasPMatcher("random", resize_max=256, threshold=0.0, fuse_repvgg=True)
    a, b = textured_image(192, 256, seed=13), textured_image(192, 256, seed=14)
    r0, r1 = exact.match(a, b), fused.match(a, b)
    assert len(r1["scores"]) > 0
    assert abs(len(r1["scores"]) - len(r0["scores"])) <= 0.05 * len(r0["scores"]) + 2


def test_chunked_stages_equal_one_call(monkeypatch):
    """The memory-bounding chunks (full-resolution stages image by image, RSCA keys / values a
    few cells at a time) give exactly the outputs of one batched call."""
    from casp_hloc.models.casp.coarse_matching import RegionSelectiveBlock

    torch.manual_seed(0)
    model = CasP(casp_config("casp_lite", threshold=0.0)).eval()
    _randomize_batchnorm(model)
    imgs = [torch.from_numpy(textured_image(160, 224, seed=s)).float()[None, None] / 255
            for s in (21, 22, 23, 24)]
    data = {"image0": torch.cat(imgs[:2]), "image1": torch.cat(imgs[2:])}
    with torch.inference_mode():
        model.chunk_pixels = None
        one = model(data)
        model.chunk_pixels = 1
        monkeypatch.setattr(RegionSelectiveBlock, "gathered_elements", 3000)
        chunked = model(data)
    assert one["coarse_indices"].shape[1] > 10
    for k in ("feat_2x1", "feat_8x0", "rsca_8x0", "rsca_8x1", "coarse_heatmap0_to_1",
              "coarse_indices", "fine_window0", "fine_window1", "points0", "points1"):
        assert torch.equal(one[k], chunked[k]), k


def test_reverse_probabilities_equal_dense_lookup():
    """The cell-level reverse lookup equals the dense definition: for token i and candidate j,
    the probability that j gives to i, or 0 when i is not among j's candidates."""
    from casp_hloc.models.casp.coarse_matching import (cells_to_raster, prior_candidates,
                                                       reverse_probabilities)

    g = torch.Generator().manual_seed(0)
    (h0, w0), (h1, w1), k = (6, 8), (4, 10), 3
    l0, l1 = h0 * w0 // 4, h1 * w1 // 4
    p01 = torch.stack([torch.randperm(l1, generator=g)[:k] for _ in range(l0)])[None]
    p10 = torch.stack([torch.randperm(l0, generator=g)[:k] for _ in range(l1)])[None]
    q1c = torch.rand(1, l1, 4, 4 * k, generator=g)
    rev = cells_to_raster(reverse_probabilities(q1c, p01, p10), h0, w0)[0]   # (L8_0, 4k)
    cand01 = cells_to_raster(prior_candidates(p01, w1 // 2)[:, :, None].expand(-1, -1, 4, -1),
                             h0, w0)[0]
    cand10 = cells_to_raster(prior_candidates(p10, w0 // 2)[:, :, None].expand(-1, -1, 4, -1),
                             h1, w1)[0]
    q1 = cells_to_raster(q1c, h1, w1)[0]
    expected = torch.zeros_like(rev)
    for i in range(h0 * w0):
        for a, j in enumerate(cand01[i].tolist()):
            hits = (cand10[j] == i).nonzero().flatten().tolist()
            if hits:
                expected[i, a] = q1[j, hits[0]]
    assert (expected > 0).sum() > 10 and (expected == 0).sum() > 10
    assert torch.equal(rev, expected)


@pytest.fixture(scope="module")
def warped_pair():
    """A textured image and a mild homography of it (the shipped weights match it densely)."""
    import cv2

    a = textured_image(480, 640, seed=3)
    H = np.array([[0.95, 0.05, 12], [-0.04, 0.97, 8], [2e-5, 1e-5, 1]])
    return a, cv2.warpPerspective(a, H, (640, 480))


@pytest.fixture(scope="module")
def exact_shipped():
    return CasPMatcher(resize_max=320)


def test_fast_mode_agrees_with_exact(warped_pair, exact_shipped):
    """fast=True (bf16 stages forced on, so the check runs on any CPU) keeps >= 97 % of the
    exact matches within 1 px (measured 98.8 % here, 98.0 % on a sacre_coeur pair at 1152 and
    98.6 % at 640); the float32 fast mode (fused RepVGG + SDPA) keeps >= 99 %."""
    from casp_hloc.eval.common import match_agreement

    ref = exact_shipped.match(*warped_pair)
    assert len(ref["scores"]) > 300
    fast = CasPMatcher(resize_max=320)
    assert fast.model.fast(bf16=True) is fast.model
    assert fast.model.precision == "bf16-autocast"
    agree = match_agreement(ref, fast.match(*warped_pair))
    assert agree["within_1"] >= 0.97, agree
    assert agree["same"] < 1.0  # the fast mode really ran another computation
    fp32 = CasPMatcher(resize_max=320)
    fp32.model.fast(bf16=False)
    assert fp32.model.precision == "fp32"
    assert match_agreement(ref, fp32.match(*warped_pair))["within_1"] >= 0.99


def test_fast_option_and_back_to_exact(warped_pair, exact_shipped):
    from casp_hloc.utils.cpu import has_fast_bf16

    m = CasPMatcher(resize_max=320, fast=True)
    assert m.model.precision == ("bf16-autocast" if has_fast_bf16() else "fp32")
    assert m.fingerprint != exact_shipped.fingerprint
    out = m.match(*warped_pair)
    assert out["keypoints1"].dtype == np.float32 and len(out["scores"]) > 300
    m.model.fast(False)
    ref = exact_shipped.match(*warped_pair)
    back = m.match(*warped_pair)
    for k in ("keypoints0", "keypoints1", "scores"):
        np.testing.assert_array_equal(back[k], ref[k])
    with pytest.raises(ValueError, match="Unknown bf16 stages"):
        m.model.fast(bf16=True, bf16_stages=("no_such_stage",))


def test_fast_mode_channels_last_option(warped_pair, exact_shipped):
    from casp_hloc.eval.common import match_agreement

    m = CasPMatcher(resize_max=320)
    m.model.fast(bf16=False, channels_last=True)
    assert m.model.low_level_encoder.conv.weight.is_contiguous(memory_format=torch.channels_last)
    agree = match_agreement(exact_shipped.match(*warped_pair), m.match(*warped_pair))
    assert agree["within_1"] >= 0.99, agree


def _fine_inputs(dims, n, h, w, m, seed):
    """Random (x2, x4, x8) maps of an h x w image batch and m sorted (batch, token) pairs that
    include the four corner tokens (windows reaching over every border)."""
    g = torch.Generator().manual_seed(seed)
    c2, c4, c8 = dims
    feats = [torch.randn(n, c, h // s, w // s, generator=g) for c, s in ((c2, 2), (c4, 4), (c8, 8))]
    h8, w8 = h // 8, w // 8
    corners = torch.tensor([0, w8 - 1, (h8 - 1) * w8, h8 * w8 - 1])
    tokens = torch.cat([corners, torch.randint(0, h8 * w8, (m - 4,), generator=g)])
    batch = torch.randint(0, n, (m,), generator=g)
    batch, order = batch.sort(stable=True)
    return feats, batch, tokens[order]


@pytest.mark.parametrize("dims,n,h,w,m", [((64, 64, 128), 1, 96, 160, 12),
                                          ((16, 24, 32), 2, 64, 96, 30),
                                          ((8, 8, 16), 1, 32, 64, 5)])
def test_sparse_fine_fusion_equals_dense_windows(dims, n, h, w, m):
    """The fusion evaluated only around the match windows gives the dense windows (float
    summation order aside), borders and batches included; unmatched images are never read."""
    from casp_hloc.models.casp.fine_matching import FinePreprocess, SparseFusion

    pre = FinePreprocess(list(dims)).eval()
    _randomize_batchnorm(pre, seed=1)
    feats, batch, tokens = _fine_inputs(dims, n, h, w, m, seed=2)
    with torch.no_grad():
        dense = pre._fuse_and_crop(feats, batch, tokens, None)
        sparse = SparseFusion(pre, feats, batch, tokens)
        assert 0 < sparse.fraction < 1
        windows = sparse.windows()
    assert windows.shape == dense.shape == (m, dims[0], 5, 5)
    assert dense.abs().max() > 0.5
    torch.testing.assert_close(windows, dense, atol=2e-5, rtol=1e-5)
    # the windows of border tokens really reach outside the map (zeros there)
    assert (windows[:4] == 0).all(dim=1).any()


def test_sparse_fine_fusion_is_used_only_when_it_pays(monkeypatch):
    """FinePreprocess.sparse: sparse windows for few matches, the dense path when the windows
    cover most of the map, and always the dense path in training."""
    from casp_hloc.models.casp import fine_matching
    from casp_hloc.models.casp.fine_matching import FinePreprocess

    dims = (16, 24, 32)
    pre = FinePreprocess(list(dims)).eval()
    pre.sparse = True
    calls = []
    real = fine_matching.SparseFusion.windows
    monkeypatch.setattr(fine_matching.SparseFusion, "windows",
                        lambda self: calls.append(self.fraction) or real(self))
    few = _fine_inputs(dims, 1, 128, 128, 6, seed=3)
    everything = (few[0], torch.zeros(256, dtype=torch.long), torch.arange(256))
    with torch.no_grad():
        pre._fuse_and_crop(*few, None)
        assert len(calls) == 1 and calls[0] < pre.sparse_max_fraction
        dense_all = pre._fuse_and_crop(*everything, None)
        assert len(calls) == 1                  # every token matched: dense
        pre.sparse = False
        assert torch.equal(dense_all, pre._fuse_and_crop(*everything, None))
    pre.sparse = True
    pre.train()
    pre._fuse_and_crop(*few, None)
    assert len(calls) == 1


def test_fast_mode_sparse_fine_alone_keeps_the_matches(warped_pair, exact_shipped):
    """fast(bf16/fuse/sdpa off, sparse_fine on) changes only the fine windows' summation order:
    the same coarse matches, points within 1e-3 px of the exact mode."""
    m = CasPMatcher(resize_max=320)
    m.model.fast(bf16=False, fuse=False, sdpa=False)
    assert m.model.fine_preprocess.sparse
    ref = exact_shipped.match(*warped_pair)
    out = m.match(*warped_pair)
    np.testing.assert_array_equal(out["keypoints0"], ref["keypoints0"])
    np.testing.assert_allclose(out["keypoints1"], ref["keypoints1"], atol=1e-3)
    m.model.fast(False)
    assert not m.model.fine_preprocess.sparse


def test_head_split_cell_attention_equals_gathered_attention():
    """RSCA attention gathered straight into the head-split layout equals multi-head attention
    over explicitly gathered prior cells (batch of 2, ties of priors included)."""
    from casp_hloc.models.casp.coarse_matching import cell_attention, gather_cells, split_heads
    from casp_hloc.models.casp.interaction import attention

    g = torch.Generator().manual_seed(0)
    n, l0, l1, k, c, heads = 2, 12, 9, 3, 32, 4
    q, kc, vc = (torch.randn(n, l, 4, c, generator=g) for l in (l0, l1, l1))
    priors = torch.randint(0, l1, (n, l0, k), generator=g)
    priors[0, 0] = 5                                   # one cell naming the same prior k times
    ref = attention(q, gather_cells(kc, priors), gather_cells(vc, priors), heads)
    out = cell_attention(*(split_heads(t, heads) for t in (q, kc, vc)), priors)
    out = out.permute(0, 2, 3, 1, 4).reshape(n, l0, 4, c)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-6)
    # gather_cells itself: cell (b, l) rank r member m is cells[b, priors[b, l, r], m]
    cells = gather_cells(kc, priors)
    assert torch.equal(cells[1, 4, 4 * 2 + 3], kc[1, priors[1, 4, 2], 3])


def test_preprocessor_is_the_matchers_one_picklable_size_rule():
    import pickle

    from casp_hloc.matchers.casp import Preprocessor

    m = CasPMatcher("random", resize_max=160)
    prep = m.preprocessor
    assert prep == Preprocessor(160, False, m.model.max_side)
    assert pickle.loads(pickle.dumps(prep)) == prep  # DataLoader workers get a copy
    image = np.zeros((128, 313), np.uint8)
    got, want = prep(image, "x"), m.prepare(image, "x")
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert got[0].shape == (64, 160)
    sizes = {"ok.jpg": (313, 128), "tiny.jpg": (60, 40)}
    with pytest.raises(ValueError, match=r"^1 image\(s\) cannot be fed to CasP at resize_max=160 "
                                         r"\(each network side must be in \[64, \d+\]\): "
                                         r"tiny.jpg \(60x40 -> 32x32\)$"):
        prep.check_sizes(sizes)
    assert prep.check_sizes({"ok.jpg": (313, 128)}) == {"ok.jpg": (160, 64)}
    with pytest.raises(ValueError, match="tiny is too small for CasP: 60x40 becomes 32x32"):
        prep(np.zeros((40, 60), np.uint8), "tiny")
    big = Preprocessor(None, False, m.model.max_side)
    with pytest.raises(ValueError, match="too large for CasP"):
        big(np.zeros((100, 4000), np.uint8), "big")


def test_images_encoded_once_match_as_the_pair_forward(warped_pair, exact_shipped):
    """encode_prepared (one image, the per-image encoders) + match_encoded (the pair stages) give
    the pair forward's results up to float rounding (the forward encodes both images as one
    batch of two); a batch of two encoded pairs gives each pair's single result."""
    from casp_hloc.eval.common import match_agreement

    m = exact_shipped
    a, b = warped_pair
    ref = m.match(a, b)
    (ia, sa), (ib, sb) = m.prepare(a), m.prepare(b)
    fa, fb = m.encode_prepared(ia), m.encode_prepared(ib)
    assert set(fa) == {"feat_2x", "feat_4x", "feat_8x", "selfcoc_16x", "selfcoc_32x"}
    h, w = ia.shape
    assert sum(t.numel() * t.element_size() for t in fa.values()) == m.feature_bytes((w, h))
    one = m.match_encoded([(fa, sa, fb, sb)])[0]
    assert len(ref["scores"]) > 300
    assert abs(len(one["scores"]) - len(ref["scores"])) <= 0.01 * len(ref["scores"])
    agree = match_agreement(ref, one)
    assert agree["within_1"] >= 0.99, agree
    two = m.match_encoded([(fb, sb, fa, sa), (fa, sa, fb, sb)])
    assert match_agreement(one, two[1])["within_1"] >= 0.99
    assert match_agreement(m.match(b, a), two[0])["within_1"] >= 0.99


def test_model_mode_names_every_switch(exact_shipped):
    m = CasPMatcher(resize_max=320)
    exact = m.model.mode()
    assert m.model.fuse_repvgg().mode() != exact
    m.model.fast(False)
    assert m.model.mode() == exact
    assert m.model.use_sdpa(True).mode() != exact
    m.model.fast(False)
    assert m.model.fast(bf16=False).mode() not in (exact, m.model.fast(bf16=True).mode())
