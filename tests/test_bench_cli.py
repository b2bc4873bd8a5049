"""Argument handling of the matcher benchmark and of the prepared GPU run (no timing, no GPU)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_matcher.py"
GPU = REPO / "benchmarks" / "gpu_matcher.sh"
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=120, **kw)


def test_bench_help_and_dry_run():
    out = _run([sys.executable, str(BENCH), "--help"])
    assert out.returncode == 0 and "--official" in out.stdout and "alternates" in out.stdout
    out = _run([sys.executable, str(BENCH), "--device", "cuda", "--models", "lite", "full",
                "--sizes", "640", "1152", "--variants", "fp16", "bf16", "--batch", "4",
                "--dry_run"])
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 2 * 2 * 2 and all(l.startswith("row ") for l in lines)
    assert all("--device cuda" in l and "--batch 4" in l for l in lines)
    assert sum("--variant bf16" in l and "--model full" in l for l in lines) == 2


def test_bench_official_plan_and_errors(tmp_path):
    fake = tmp_path / "official"
    out = _run([sys.executable, str(BENCH), "--models", "lite", "--sizes", "832", "--device",
                "cpu", "--official", str(fake), "--dry_run"])
    assert out.returncode == 0, out.stderr
    kinds = [l.split()[0] for l in out.stdout.splitlines()]
    assert kinds == ["row", "row", "row", "side"]  # exact, fast, official RSS rows + side by side
    assert "--variant official" in out.stdout and f"--official {fake}" in out.stdout
    out = _run([sys.executable, str(BENCH), "--sizes", "640", "--device", "cpu", "--official",
                str(fake)])
    assert out.returncode != 0 and "not an exported tree of the official CasP" in out.stderr
    assert "Traceback" not in out.stderr
    out = _run([sys.executable, str(BENCH), "--variants", "official", "--device", "cpu"])
    assert out.returncode == 2 and "needs --official" in out.stderr
    out = _run([sys.executable, str(BENCH), "--variants", "fp16", "--device", "cpu"])
    assert out.returncode == 2 and "not available on cpu" in out.stderr


def test_gpu_script_help_dry_run_and_bad_argument(tmp_path):
    out = _run(["bash", str(GPU), "--help"])
    assert out.returncode == 0 and "--dry-run" in out.stdout and "timeout_s" in out.stdout
    out = subprocess.run(["bash", str(GPU), "--dry-run"], capture_output=True, text=True,
                         env={**ENV, "OUT": str(tmp_path / "out")}, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert not (tmp_path / "out").exists()  # a dry run writes nothing
    assert "nvidia-smi" in out.stdout
    assert out.stdout.count("bench_matcher.py --device cuda") == 2  # single and batched steps
    rows = [l for l in out.stdout.splitlines() if l.startswith("row ")]
    assert len(rows) == 2 * 3 * 4 + 2 * 3 * 2
    assert any("--batch 4" in l and "--variant bf16" in l for l in rows)
    out = _run(["bash", str(GPU), "--bogus"])
    assert out.returncode == 2 and "unknown argument" in out.stderr


def test_encoder_cache_and_stage_benchmarks_help_and_a_tiny_stage_table(tmp_path):
    for name in ("bench_encoder_cache.py", "bench_stages.py"):
        out = _run([sys.executable, str(REPO / "benchmarks" / name), "--help"])
        assert out.returncode == 0 and "usage" in out.stdout, out.stderr
    out = _run([sys.executable, str(REPO / "benchmarks" / "bench_encoder_cache.py"), "pairs",
                "--image_dir", str(tmp_path / "none")])
    assert out.returncode == 1 and out.stderr.startswith("error:") and "not found" in out.stderr
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    images = []
    for i in range(2):
        images.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(images[-1]), (rng.random((96, 128)) * 255).astype(np.uint8))
    out = _run([sys.executable, str(REPO / "benchmarks" / "bench_stages.py"), "--weights", "random",
                "--images", *map(str, images), "--size", "128", "--runs", "1", "--threads", "1", "--threshold", "0",
                "--variants", "exact", "fast_fp32"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("CPU: ") and "bf16" in out.stdout.splitlines()[0]
    for stage in ("low_level_encoder", "high_level_encoder", "coarse_module", "coarse_matching",
                  "fine_preprocess"):
        assert out.stdout.count(f"| {stage} |") == 2


def test_nvm_benchmark_tiny():
    out = _run([sys.executable, str(REPO / "benchmarks" / "bench_nvm.py"), "--scale", "0.002"])
    assert out.returncode == 0, out.stderr
    row = [line for line in out.stdout.splitlines() if line.startswith("| 8 |")]
    assert row, out.stdout  # 4328 * 0.002 = 8 cameras
    assert row[0].split("|")[-2].strip() == "0"  # exact measurements reproject exactly


def test_learning_curve_fit_plot_and_estimate(tmp_path):
    """Runs on a known line AUC@10 = 5 + 10 log10(steps) give back that line and the step
    count where it crosses SIFT's AUC@10; a flat curve gives no estimate."""
    import json
    import math

    import plot_learning_curve as plc

    def run(step, auc10):
        path = tmp_path / f"{step}_{auc10}.json"
        m = {"casp": {"auc@3": 0.0, "auc@5": 1.0, "auc@10": auc10, "precision@5": 0.3, "correct@5": 50},
             "sift": {"auc@3": 15.0, "auc@5": 23.0, "auc@10": 33.4, "precision@5": 0.5, "correct@5": 300}}
        path.write_text(json.dumps({"label": f"s{step}", "parts": {"cmp": {"methods": m}}}))
        return f"{step}:{path}"

    steps = [100, 300, 1000, 3000]
    rows = plc.read_runs([run(s, 5 + 10 * math.log10(s)) for s in steps])
    est = plc.estimate(rows, 33.4, 0)
    assert abs(est["slope_per_decade"] - 10) < 1e-9 and abs(est["intercept"] - 5) < 1e-9
    assert abs(math.log10(est["steps_to_target"]) - 2.84) < 1e-9
    assert est["steps_low"] <= est["steps_to_target"] <= est["steps_high"]
    dipped = plc.read_runs([run(10, 30.0)] + [run(s, 5 + 10 * math.log10(s)) for s in steps])
    assert abs(plc.estimate(dipped, 33.4, 0, min_step=100)["slope_per_decade"] - 10) < 1e-9
    flat = plc.read_runs([run(s, 12.0 + (0.5 if i % 2 else -0.5)) for i, s in enumerate(steps)])
    est_flat = plc.estimate(flat, 33.4, 0)
    assert "steps_to_target" not in est_flat and est_flat["steps_at_least"] > 3000
    svg = plc.svg(rows, tmp_path / "c.svg").read_text()
    assert svg.startswith("<svg") and svg.count("<circle") == 2 * len(steps) and "OpenCV SIFT" in svg
    out = _run([sys.executable, str(REPO / "benchmarks" / "plot_learning_curve.py"), "--runs",
                run(100, 25.0), run(1000, 35.0), run(10000, 45.0), "--seconds_per_step", "3600",
                "--out", str(tmp_path / "d.svg")])
    assert out.returncode == 0, out.stderr
    assert "compute to reach SIFT's AUC@10: 692 core-hours" in out.stdout  # 10^2.84 steps x 1 h


def test_train_size_sift_reference_is_built_aside_and_renamed_into_place(tmp_path):
    """The SIFT reference of bench_train_size: an interrupted build of the old layout is
    replaced, the finished one lands in one rename (no build folder left) and is reused."""
    import bench_train_size as bts

    from casp_hloc.synthetic import make_scene, orbit_views, write_images

    views = orbit_views(5, width=320, height_px=240, arc_deg=40, seed=4, jitter=0.1)
    write_images(make_scene(seed=4), views, tmp_path / "images", supersample=1)
    out = tmp_path / "ref"
    out.mkdir()
    (out / "database.db").write_text("half-written")  # a run stopped in the middle
    model = bts.sacre_coeur_sift_model(tmp_path / "images", out)
    assert model.is_dir() and out in model.parents and (model / "points3D.bin").exists()
    assert not (out / "largest.txt").read_text().startswith("/")  # relative: the folder moved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "ref"]
    stamp = (model / "points3D.bin").stat().st_mtime_ns
    assert bts.sacre_coeur_sift_model(tmp_path / "images", out) == model
    assert (model / "points3D.bin").stat().st_mtime_ns == stamp
