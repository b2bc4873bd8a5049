"""Numerical equivalence with the official CasP forward pass (../shared/casp_reference)."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch

from casp_hloc.models.casp import CasP, casp_config

pytestmark = pytest.mark.shared


def _manifest(shared_dir, variant):
    return json.loads((shared_dir / "casp_reference" / f"state_dict_{variant}.json").read_text())


def _reference_weights(shared_dir, variant="lite"):
    spec = importlib.util.spec_from_file_location(
        "make_weights", shared_dir / "casp_reference" / "make_weights.py")
    make_weights = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_weights)
    make_state_dict, state_dict_sha256 = make_weights.make_state_dict, make_weights.state_dict_sha256
    sd = make_state_dict(str(shared_dir / "casp_reference" / f"state_dict_{variant}.json"), 0)
    return sd, state_dict_sha256(sd)


@pytest.mark.parametrize("variant", ["full", "lite"])
def test_state_dict_matches_manifest(shared_dir, variant):
    model = CasP(casp_config(f"casp_{variant}"))
    ours = model.state_dict()
    entries = _manifest(shared_dir, variant)["entries"]
    assert sorted(ours) == sorted(e["key"] for e in entries)
    for e in entries:
        t = ours[e["key"]]
        assert list(t.shape) == e["shape"], e["key"]
        assert str(t.dtype).replace("torch.", "") == e["dtype"], e["key"]
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == _manifest(shared_dir, variant)["total_parameter_elements"]


@pytest.fixture(scope="module")
def reference_run(shared_dir):
    ref = shared_dir / "casp_reference" / "lite_pairA"
    config = json.loads((ref / "config.json").read_text())
    sd, sha = _reference_weights(shared_dir)
    assert sha == json.loads((ref / "meta.json").read_text())["weight_recipe"]["state_dict_sha256"]
    model = CasP(config).eval()
    model.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()})  # strict
    inputs = np.load(ref / "inputs.npz")
    data = {k: torch.from_numpy(inputs[k]) for k in ("image0", "image1", "scale0", "scale1")}
    torch.set_num_threads(2)
    with torch.no_grad():
        out = model(data)
    return model, out, dict(np.load(ref / "outputs.npz")), ref


# the documented two-ulp order tie in the float32 reference (README section 2.5)
TIE_ROW, TIE_TOKENS = 728, [2896, 2897, 2976, 2977]


def test_discrete_decisions_identical(reference_run):
    _, out, ref, _ = reference_run
    np.testing.assert_array_equal(out["coarse_indices"].numpy(), ref["coarse_indices"])
    np.testing.assert_array_equal(out["fine_cls_indices"].numpy(), ref["fine_cls_indices"])
    np.testing.assert_array_equal(out["prior_topk1_to_0"].numpy(), ref["prior_topk1_to_0"])
    np.testing.assert_array_equal(out["coarse_candidates1_to_0"].numpy(),
                                  ref["coarse_candidates1_to_0"])
    for key, rows in (("prior_topk0_to_1", [TIE_ROW]), ("coarse_candidates0_to_1", TIE_TOKENS)):
        ours, theirs = out[key].numpy()[0], ref[key][0]
        other = np.setdiff1d(np.arange(len(theirs)), rows)
        np.testing.assert_array_equal(ours[other], theirs[other])
        for r in rows:  # compare the tied rows as sets
            assert set(ours[r]) == set(theirs[r])
    for key in ("points0_coarse", "points1_coarse", "points0_pixel", "points1_pixel",
                "fine_cls_biases0", "fine_cls_biases1", "points0_subpixel"):
        np.testing.assert_array_equal(out[key].numpy(), ref[key], err_msg=key)


FEATURE_MAPS = ["feat_8x0", "feat_8x1", "selfcoc_16x0", "selfcoc_16x1", "selfcoc_32x0",
                "selfcoc_32x1", "interaction_16x0", "interaction_16x1", "prior_topk_values1_to_0",
                "rsca_fused_8x0", "rsca_fused_8x1", "rsca_8x0", "rsca_8x1", "coarse_heatmap0_to_1",
                "coarse_heatmap1_to_0", "fine_window0", "fine_window1"]


@pytest.mark.parametrize("key", FEATURE_MAPS)
def test_feature_maps_within_tolerance(reference_run, key):
    _, out, ref, _ = reference_run
    ours, theirs = out[key].numpy(), ref[key]
    assert ours.shape == theirs.shape
    assert np.abs(ours - theirs).max() <= 1e-4 * np.abs(theirs).max(), key


def test_encoder_crops(reference_run):
    _, out, ref, _ = reference_run
    for k in ("feat_2x", "feat_4x"):
        for s in "01":
            ours, theirs = out[f"{k}{s}"][:, :, :32, :32].numpy(), ref[f"{k}_crop{s}"]
            assert np.abs(ours - theirs).max() <= 1e-4 * np.abs(theirs).max()


def test_final_outputs(reference_run):
    _, out, ref, _ = reference_run
    np.testing.assert_allclose(out["scores"].numpy(), ref["scores"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(out["fine_reg_four_point"].numpy(), ref["fine_reg_four_point"],
                               atol=1e-5, rtol=0)
    np.testing.assert_allclose(out["fine_reg_biases"].numpy(), ref["fine_reg_biases"],
                               atol=1e-5, rtol=0)
    for key in ("points1_subpixel", "points0", "points1"):
        np.testing.assert_allclose(out[key].numpy(), ref[key], atol=1e-3, rtol=0, err_msg=key)


def test_fine_heatmap(reference_run):
    """End to end the 64x64 heatmap inherits the fine-window rounding (values up to 250, the
    official float32 vs float64 runs differ by 5.6e-4 here); fed the reference windows, the
    pixel-level stage alone must match at 1e-4 of the maximum."""
    model, out, ref, _ = reference_run
    theirs = ref["fine_cls_heatmap_first64"]
    assert np.abs(out["fine_cls_heatmap"][:64].numpy() - theirs).max() <= 2e-3
    with torch.no_grad():
        iso = model.fine_cls_matching(torch.from_numpy(ref["fine_window0"]),
                                      torch.from_numpy(ref["fine_window1"]))
    assert np.abs(iso["fine_cls_heatmap"][:64].numpy() - theirs).max() <= 1e-4 * np.abs(theirs).max()
    np.testing.assert_array_equal(iso["fine_cls_indices"].numpy(), ref["fine_cls_indices"])


def test_stages_in_isolation(reference_run):
    """Feed each stage the reference input of that stage (README section 4.3)."""
    model, _, ref, _ = reference_run
    t = {k: torch.from_numpy(v) for k, v in ref.items()}
    with torch.no_grad():
        reg = model.fine_reg_matching(t["fine_window0"], t["fine_window1"],
                                      t["fine_cls_biases0"], t["fine_cls_biases1"])
        coarse = model.coarse_matching(t["feat_8x0"], t["feat_8x1"], t["interaction_16x0"],
                                       t["interaction_16x1"])
    np.testing.assert_allclose(reg["fine_reg_four_point"].numpy(), ref["fine_reg_four_point"],
                               atol=1e-5, rtol=0)
    np.testing.assert_array_equal(coarse["coarse_indices"].numpy(), ref["coarse_indices"])
    for k in ("rsca_8x0", "rsca_8x1", "coarse_heatmap0_to_1"):
        assert np.abs(coarse[k].numpy() - ref[k]).max() <= 1e-4 * np.abs(ref[k]).max()


def test_float64_matches_official_float64(reference_run):
    model, _, _, ref = reference_run
    model64 = CasP(model.config).eval()
    model64.load_state_dict(model.state_dict())
    model64 = model64.double()
    inputs = np.load(ref / "inputs.npz")
    data = {k: torch.from_numpy(inputs[k]).double() for k in ("image0", "image1", "scale0", "scale1")}
    with torch.no_grad():
        out = model64(data)
    ref64 = np.load(ref / "outputs_float64.npz")
    for k in ("coarse_indices", "fine_cls_indices", "prior_topk0_to_1", "prior_topk1_to_0"):
        np.testing.assert_array_equal(out[k].numpy(), ref64[k], err_msg=k)
    np.testing.assert_allclose(out["scores"].numpy(), ref64["scores"], atol=1e-7, rtol=0)
    for k in ("points0", "points1", "points1_subpixel"):
        np.testing.assert_allclose(out[k].numpy(), ref64[k], atol=1e-4, rtol=0, err_msg=k)
    for k in ("interaction_16x0", "interaction_16x1"):
        assert np.abs(out[k].numpy() - ref64[k]).max() <= 1e-6 * np.abs(ref64[k]).max()


@pytest.mark.parametrize("size", [640, 832, 864, 1152, 1600])
def test_positional_table(shared_dir, size):
    from casp_hloc.models.casp.position_encoding import SinusoidalPositionalEncoding

    ref = np.load(shared_dir / "casp_reference" / "posenc_reference.npz")
    pe = SinusoidalPositionalEncoding()
    for h, w in ((size, size // 2), (size // 2, size)):  # portrait and landscape agree
        table = pe(h, w).numpy()
        # one-ulp differences of exp/sin between CPU kernels: 2e-5 at angles up to 256 rad
        np.testing.assert_allclose(table[:16, :16], ref[f"table_maxside{size}_first16"], atol=2e-5)
        np.testing.assert_allclose(table[::16, ::16], ref[f"table_maxside{size}_stride16"], atol=2e-5)
