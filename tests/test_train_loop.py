"""Training loop: a few steps reduce the loss, resume is exact, time budget, export, CLI."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from casp_hloc.conf import merge
from casp_hloc.train import supervision
from casp_hloc.train.data import HomographyPairs, collate
from casp_hloc.train.losses import casp_loss
from casp_hloc.train.trainer import build_model, confs, default_conf, export, main, pe_offsets
from casp_hloc.train.weights_io import trained_train_size
from casp_hloc.weights import WEIGHTS, load_checkpoint, sha256sum

from test_train_data import texture

TINY = {"homography": {"size": (64, 64), "photometric": False, "rotation_deg": 10.0, "rotation_wide_prob": 0.0,
                       "scale_range": (0.8, 1.25), "perspective": 0.05},
        "pairs_per_photo": 3, "batch_size": 1, "warmup_steps": 1, "lr": 1e-4, "max_fine": 16,
        "checkpoint_every_s": 1e9, "log_every": 1}


@pytest.fixture
def photos(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), cv2.GaussianBlur(texture(160, 200, 5), (0, 0), 1.5))
    return d


def test_few_steps_reduce_loss(photos):
    conf = merge(default_conf, TINY)
    torch.manual_seed(0)
    model = build_model(conf)
    model.train()
    ds = HomographyPairs(photos, conf["homography"], length=2)
    batch = collate([ds[0], ds[1]])
    spv = supervision.build(batch["samples"], ds.size, conf["max_fine"])
    assert spv["gt8"].shape[1] > 20
    data = {"image0": batch["image0"], "image1": batch["image1"],
            **{k: spv[k] for k in ("spv_prior0to1", "spv_prior1to0", "spv_coarse_indices")}}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    losses = []
    for _ in range(4):
        loss, logs = casp_loss(model(data), spv)
        losses.append(loss.item())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.8 * losses[0], losses


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def test_resume_is_exact_and_budget_and_export(photos, tmp_path):
    conf = merge(default_conf, TINY)
    straight = main(conf, photos, tmp_path / "a", max_steps=3, num_threads=1)
    main(conf, photos, tmp_path / "b", max_steps=1, num_threads=1)
    with pytest.raises(FileExistsError):
        main(conf, photos, tmp_path / "b", max_steps=3)
    with pytest.raises(ValueError, match="another conf"):
        main(merge(conf, {"lr": 5e-4}), photos, tmp_path / "b", max_steps=3, resume=True)
    resumed = main(conf, photos, tmp_path / "b", max_steps=3, resume=True, num_threads=1)
    wa, wb = _weights(straight), _weights(resumed)
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)
    ck = torch.load(resumed, map_location="cpu", weights_only=False)
    assert ck["step"] == 3 and "optimizer" in ck and "rng" in ck
    # the loss log has one record per step, continued across the resume
    steps = [json.loads(line)["step"] for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]
    # a zero time budget stops before the first step and still saves
    out = main(conf, photos, tmp_path / "c", max_steps=3, time_budget=0.0)
    assert torch.load(out, map_location="cpu", weights_only=False)["step"] == 0
    # the CPU budget counts the whole run across resumes: the resumed run "b" already spent more
    # than a millisecond, so a budget of one stops it before any new step; the count only grows
    spent = ck["cpu_seconds"]
    assert spent > 0.001
    out = main(conf, photos, tmp_path / "b", max_steps=6, resume=True, cpu_budget=0.001)
    again = torch.load(out, map_location="cpu", weights_only=False)
    assert again["step"] == 3 and again["cpu_seconds"] >= spent
    # fp16 export: small and loadable into the model
    w = export(straight, tmp_path / "w.pth")
    assert w.stat().st_size < 30 * 2**20
    sd = torch.load(w, map_location="cpu")["state_dict"]
    assert all(v.dtype == torch.float16 for v in sd.values() if v.is_floating_point())
    model = build_model(conf)
    model.load_state_dict(sd)
    for k, v in model.state_dict().items():
        ref = wa[k].half().to(v.dtype) if wa[k].is_floating_point() else wa[k]
        torch.testing.assert_close(v, ref, rtol=0, atol=0, msg=k)


def test_export_records_the_train_size_it_was_trained_with(photos, tmp_path):
    """The exported file and its weights-table entry carry the positional rule of training:
    the crop's long side, plus 8 px per token of position offset."""
    conf = merge(default_conf, {**TINY, "homography": {"size": (96, 64)}})
    assert trained_train_size(conf) == 96
    assert trained_train_size(merge(conf, {"position_offset": 4})) == 96 + 32
    ckpt = main(conf, photos, tmp_path / "a", max_steps=1, num_threads=1)
    w = export(ckpt, tmp_path / "w.pth")
    sd, meta = load_checkpoint(w)
    assert meta["train_size"] == 96 and meta["model"] == "casp_lite" and meta["step"] == 1
    entry = json.loads((tmp_path / "w.pth.entry.json").read_text())
    assert entry == {"file": "w.pth", "sha256": sha256sum(w), "model": "casp_lite", "train_size": 96}
    assert set(entry) <= set(WEIGHTS["casp_hloc_lite"].__dataclass_fields__)
    from casp_hloc.matchers import CasPMatcher
    m = CasPMatcher(str(w), resize_max=128)
    assert m.conf["train_size"] == 96 and m.model.positional_encoding.train_size == 96
    # the checkpoint saved while training carries the same record
    assert load_checkpoint(tmp_path / "a" / "latest_fp16.pth")[1]["train_size"] == 96


def test_keep_steps_keeps_the_weights_of_those_steps(photos, tmp_path):
    """keep_steps (for a learning curve) keeps the weights of exactly those steps, across a
    resume: step 1 equals a run stopped there (warm-up of one step: the same rate whatever
    max_steps), the last step equals the final checkpoint."""
    conf = merge(default_conf, {**TINY, "keep_steps": [1, 3, 4, 7]})
    main(conf, photos, tmp_path / "a", max_steps=2, num_threads=1)
    last = main(conf, photos, tmp_path / "a", max_steps=4, resume=True, num_threads=1)
    kept = sorted(p.name for p in (tmp_path / "a" / "keep").iterdir())
    assert kept == ["step_000001.pth", "step_000003.pth", "step_000004.pth"]  # 7: past max_steps
    once = main(conf, photos, tmp_path / "b", max_steps=1, num_threads=1)
    for step, ckpt in ((1, once), (4, last)):
        sd, meta = load_checkpoint(tmp_path / "a" / "keep" / f"step_{step:06d}.pth")
        assert meta["step"] == step and meta["train_size"] == 64
        for k, v in _weights(ckpt).items():
            torch.testing.assert_close(sd[k], v.half().to(sd[k].dtype) if v.is_floating_point() else v,
                                       rtol=0, atol=0, msg=k)


def test_position_offsets_are_a_pure_function_of_the_step(photos, tmp_path):
    conf = merge(default_conf, {**TINY, "position_offset": 5})
    assert pe_offsets(0, merge(default_conf, TINY)) == {}
    draws = [pe_offsets(s, conf) for s in range(200)]
    assert draws[:3] == [pe_offsets(s, conf) for s in range(3)]
    values = np.array([d[k] for d in draws for k in ("pe_offset0", "pe_offset1")])
    assert values.min() == 0 and values.max() == 5  # the whole range is drawn
    # position-robust training runs, resumes exactly, and refuses offsets past the table
    straight = main(conf, photos, tmp_path / "a", max_steps=2, num_threads=1)
    main(conf, photos, tmp_path / "b", max_steps=1, num_threads=1)
    resumed = main(conf, photos, tmp_path / "b", max_steps=2, resume=True, num_threads=1)
    wa, wb = _weights(straight), _weights(resumed)
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match="position_offset"):
        main(merge(conf, {"position_offset": 250}), photos, tmp_path / "c", max_steps=1)


def test_presets_are_valid():
    for name, c in confs.items():
        merge(default_conf, c)


@pytest.mark.parametrize("module", ["casp_hloc.train", "casp_hloc.train.photos", "casp_hloc.eval.homography",
                                    "casp_hloc.eval.relpose"])
def test_cli_help(module):
    r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage" in r.stdout


def test_sigterm_saves_and_exits(photos, tmp_path):
    import signal
    import time

    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "casp_hloc.train", "--data_dir", str(photos), "--run_dir", str(run),
           "--max_steps", "100000", "--num_threads", "1", "log_every=1", "homography.size=[64,64]",
           "max_fine=8", "pairs_per_photo=3"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not ((run / "log.jsonl").exists() and (run / "log.jsonl").read_text()):
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "SIGTERM" in err
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert ck["step"] >= 1
    assert (run / "latest_fp16.pth").exists()


def test_init_weights_starts_a_fresh_run_from_weights(photos, tmp_path):
    conf = merge(default_conf, TINY)
    first = main(conf, photos, tmp_path / "a", max_steps=2, num_threads=1)
    w = export(first, tmp_path / "w.pth")
    # a new run from those weights: step 0, the exported (fp16) values, its own optimizer
    out = main(conf, photos, tmp_path / "b", max_steps=0, init_weights=w, num_threads=1)
    ck = torch.load(out, map_location="cpu", weights_only=False)
    assert ck["step"] == 0 and not ck["optimizer"]["state"]
    sd = torch.load(w, map_location="cpu")["state_dict"]
    for k, v in ck["model"].items():
        torch.testing.assert_close(v, sd[k].to(v.dtype), rtol=0, atol=0, msg=k)
    assert json.loads((tmp_path / "b" / "conf.json").read_text())["init_weights"] == str(w)
    # and it trains on from there
    out = main(conf, photos, tmp_path / "b", max_steps=1, resume=True, num_threads=1)
    assert torch.load(out, map_location="cpu", weights_only=False)["step"] == 1


def test_worker_processes_give_the_in_process_batches(photos):
    from casp_hloc.train.trainer import build_dataset, step_batches

    conf = merge(default_conf, {**TINY, "max_steps": 4})
    ds = build_dataset(conf, photos)
    inline = list(step_batches(ds, conf, 1))
    workers = list(step_batches(ds, merge(conf, {"num_workers": 2}), 1))
    assert len(inline) == len(workers) == 3
    for (b0, s0), (b1, s1) in zip(inline, workers):
        torch.testing.assert_close(b0["image0"], b1["image0"], rtol=0, atol=0)
        torch.testing.assert_close(b0["image1"], b1["image1"], rtol=0, atol=0)
        assert s0.keys() == s1.keys()
        for k in s0:
            torch.testing.assert_close(s0[k], s1[k], rtol=0, atol=0, msg=k)


def _lrs(run):
    return [json.loads(line)["lr"] for line in (run / "log.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("mode", ["continue", "restart"])
def test_extending_max_steps_on_resume(photos, tmp_path, mode):
    from casp_hloc.train.trainer import lr_at

    conf = merge(default_conf, {**TINY, "lr": 1e-3, "min_lr_ratio": 0.1})
    run = tmp_path / mode
    main(conf, photos, run, max_steps=4, num_threads=1)
    before = _lrs(run)
    assert before[-1] < 0.5e-3  # well down the cosine at step 3 of 4
    main(conf, photos, run, max_steps=7, resume=True, num_threads=1, lr_on_extend=mode)
    after = _lrs(run)[4:]
    assert len(after) == 3
    if mode == "continue":  # from where it stopped, decaying towards the floor at step 7, no jump
        assert after[0] == pytest.approx(before[-1]) and np.all(np.diff(after) < 0) and after[-1] > 1e-4
    else:  # the whole schedule re-evaluated over 7 steps: the rate jumps back up
        assert after == pytest.approx([lr_at(s, merge(conf, {"max_steps": 7})) for s in (4, 5, 6)])
        assert after[0] > 1.5 * before[-1]


def test_continued_segment_decays_from_the_stopping_rate(photos, tmp_path):
    from casp_hloc.train.trainer import lr_at

    conf = merge(default_conf, {**TINY, "lr": 1e-3, "min_lr_ratio": 0.1})
    run = tmp_path / "r"
    main(conf, photos, run, max_steps=3, num_threads=1)
    # make it a 10-step run stopped at step 3 (as a time budget would), then extend it to 12
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    ck["conf"]["max_steps"] = 10
    torch.save(ck, run / "last.pt")
    stopped = lr_at(2, merge(conf, {"max_steps": 10}))
    main(merge(conf, {"max_steps": 10}), photos, run, max_steps=12, resume=True, num_threads=1)
    lrs = _lrs(run)[3:]
    assert len(lrs) == 9
    assert lrs[0] == pytest.approx(stopped) and np.all(np.diff(lrs) < 0) and lrs[-1] > 1e-4
    assert lr_at(12, merge(conf, {"max_steps": 12}), {"start_step": 3, "start_lr": stopped}) == pytest.approx(1e-4)
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert ck["lr_segment"] == {"start_step": 3, "start_lr": pytest.approx(stopped)}
    # resuming again with the same horizon keeps that segment: same rates as an uninterrupted continuation
    main(merge(conf, {"max_steps": 12}), photos, run, max_steps=14, resume=True, num_threads=1,
         lr_on_extend="continue")
    assert len(_lrs(run)) == 14
    # "restart" drops a continued segment even when the horizon does not change again (a run
    # extended with "continue" from the floor would otherwise stay at the floor)
    assert torch.load(run / "last.pt", map_location="cpu", weights_only=False)["lr_segment"] is not None
    main(merge(conf, {"max_steps": 14}), photos, run, max_steps=14, resume=True, num_threads=1,
         lr_on_extend="restart")
    assert torch.load(run / "last.pt", map_location="cpu", weights_only=False)["lr_segment"] is None
    main(merge(conf, {"max_steps": 14}), photos, run, max_steps=15, resume=True, num_threads=1,
         lr_on_extend="restart")
    assert _lrs(run)[-1] == pytest.approx(lr_at(14, merge(conf, {"max_steps": 15})))


def test_cpu_bf16_autocast_trains(photos, tmp_path):
    conf = merge(default_conf, {**TINY, "cpu_amp": "bf16"})
    out = main(conf, photos, tmp_path / "bf16", max_steps=2, num_threads=1, device="cpu")
    ck = torch.load(out, map_location="cpu", weights_only=False)
    assert ck["step"] == 2 and all(v.dtype != torch.bfloat16 for v in ck["model"].values())
    logs = _lrs(tmp_path / "bf16")
    assert len(logs) == 2
    rec = [json.loads(line) for line in (tmp_path / "bf16" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) and r["grad_norm"] > 0 for r in rec)
    with pytest.raises(ValueError, match="cpu_amp"):
        main(merge(conf, {"cpu_amp": "fp16"}), photos, tmp_path / "bad", max_steps=1, device="cpu")


def test_freeze_keeps_the_coarse_part_fixed_and_trains_the_fine_stage(photos, tmp_path):
    coarse = ["low_level_encoder", "high_level_encoder", "coarse_module", "coarse_matching"]
    conf = merge(default_conf, {**TINY, "freeze": coarse})
    first = main(merge(default_conf, TINY), photos, tmp_path / "a", max_steps=1, num_threads=1)
    before = _weights(first)
    out = main(conf, photos, tmp_path / "b", max_steps=3, init_weights=export(first, tmp_path / "w.pth"),
               num_threads=1)
    after = _weights(out)
    changed = {k for k in before if not torch.equal(before[k].half().float(), after[k].float())}
    # frozen: weights and BatchNorm running statistics bit-identical to the (fp16) start
    assert not {k for k in changed if k.split(".")[0] in coarse}, sorted(changed)[:5]
    assert any(k.startswith("fine_preprocess.") for k in changed)
    assert any(k.startswith("fine_reg_matching.") for k in changed)
    # everything frozen: no step has a trainable term; the run skips the updates and finishes
    everything = [n for n, _ in build_model(conf).named_children()]
    out = main(merge(default_conf, {**TINY, "freeze": everything}), photos, tmp_path / "d", max_steps=2,
               init_weights=tmp_path / "w.pth", num_threads=1)
    ck = torch.load(out, map_location="cpu", weights_only=False)
    assert ck["step"] == 2 and not ck["optimizer"]["state"]
    with pytest.raises(ValueError, match="unknown model modules"):
        main(merge(default_conf, {**TINY, "freeze": ["backbone"]}), photos, tmp_path / "c", max_steps=1,
             num_threads=1)
