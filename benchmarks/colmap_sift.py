"""COLMAP's own SfM pipeline (SIFT, exhaustive matching, mapping): the baseline of bench_sfm.py.

    from colmap_sift import sift_reconstruct   # with benchmarks/ on sys.path
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping

import pycolmap

from casp_hloc import colmap


def sift_reconstruct(image_dir: str | Path, output_dir: str | Path,
                     image_names: list[str] | None = None, camera_mode: str = "auto",
                     camera_model: str = "SIMPLE_RADIAL", camera_params: str | None = None,
                     max_num_features: int = 8192,
                     num_threads: int = -1, seed: int | None = 0,
                     mapper_options: Mapping | None = None, verbose: bool = False) -> dict:
    """COLMAP's own pipeline (SIFT extraction, exhaustive matching + verification,
    incremental mapping) into a fresh ``output_dir/database.db``. Returns
    {"models": [(dir, stats)], "timings": {...}, "database": counts}."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    db = output_dir / "database.db"
    for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        p.unlink(missing_ok=True)
    mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    timings = {}
    if seed is not None:
        pycolmap.set_random_seed(int(seed))
    ver = {"ransac": {"random_seed": int(seed)}} if seed is not None else {}
    with colmap.colmap_logging(verbose):
        t0 = time.perf_counter()
        pycolmap.extract_features(
            str(db), str(image_dir), image_names=list(image_names or []), camera_mode=mode,
            reader_options={"camera_model": camera_model,
                            **({"camera_params": camera_params} if camera_params else {})},
            extraction_options={"num_threads": int(num_threads), "use_gpu": False,
                                "sift": {"max_num_features": int(max_num_features)}},
            device=pycolmap.Device.cpu)
        timings["extract"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pycolmap.match_exhaustive(str(db), matching_options={"num_threads": int(num_threads),
                                                             "use_gpu": False},
                                  verification_options=ver, device=pycolmap.Device.cpu)
        timings["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    models = colmap.incremental_mapping(db, output_dir / "models", image_dir,
                                        options=mapper_options, num_threads=num_threads,
                                        seed=seed, verbose=verbose)
    timings["mapping"] = time.perf_counter() - t0
    return {"models": models, "timings": timings, "database": colmap.database_stats(db)}
