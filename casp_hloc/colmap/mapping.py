"""Triangulation with fixed poses and incremental mapping (seeded, single-threaded by
default; the mapper's log always captured, an empty result made explicit)."""
from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Iterator, Mapping

import pycolmap

from .model import model_from_reconstruction, model_stats
from .version import captured_log, colmap_logging, set_seed


def pipeline_options(options: Mapping | None, num_threads: int, seed: int | None) -> dict:
    """IncrementalPipelineOptions as a dict: threads and seeds, then ``options`` over them
    (one level of nested dicts merged); raises ValueError on options COLMAP rejects."""
    opts: dict = {"num_threads": int(num_threads)}
    if seed is not None:
        opts.update({"random_seed": int(seed), "mapper": {"random_seed": int(seed)},
                     "triangulation": {"random_seed": int(seed)}})
    for k, v in (options or {}).items():
        if isinstance(v, Mapping) and isinstance(opts.get(k), Mapping):
            opts[k] = {**opts[k], **v}
        else:
            opts[k] = v
    try:
        pycolmap.IncrementalPipelineOptions(opts)
    except Exception as e:  # pycolmap raises TypeError on unknown keys
        raise ValueError(f"Invalid COLMAP IncrementalPipelineOptions {dict(options or {})}: "
                         f"{e}") from None
    return opts


def triangulate_points(model_dir: str | Path, database_path: str | Path, output_dir: str | Path,
                       image_dir: str | Path | None = None, options: Mapping | None = None,
                       refine_intrinsics: bool = False, num_threads: int = -1,
                       seed: int | None = 0, verbose: bool = False) -> Path:
    """Triangulate the verified matches of ``database_path`` with the fixed poses of the
    reference ``model_dir`` (ids must mirror, see :func:`create_database_from_model`);
    write the model (binary) into ``output_dir``. ``options``: IncrementalPipelineOptions."""
    opts = pipeline_options(options, num_threads, seed)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction(str(model_dir))
    set_seed(seed)
    with colmap_logging(verbose):
        pycolmap.triangulate_points(rec, str(database_path), str(image_dir or output_dir),
                                    str(output_dir), clear_points=True, options=opts,
                                    refine_intrinsics=refine_intrinsics)
    return output_dir


@contextlib.contextmanager
def _progress_callbacks(stderr_fd: int, num_images: int | None) -> Iterator[dict]:
    """Mapper callbacks that advance a progress bar on ``stderr_fd`` (none if
    ``num_images`` is None)."""
    if num_images is None:
        yield {}
        return
    from tqdm import tqdm
    stream = os.fdopen(os.dup(stderr_fd), "w")
    bar = tqdm(total=num_images, desc="Mapping", unit="image", file=stream)
    try:
        yield {"initial_image_pair_callback": lambda: bar.update(2),
               "next_image_callback": lambda: bar.update(1)}
    finally:
        bar.close()
        stream.close()


def multiview_points(rec: "pycolmap.Reconstruction") -> dict[str, int]:
    """Per registered image, the 3D points it observes whose track spans at least 3 images (all
    its points in a model of 2 images): the structure that holds the image in its model.
    An image registered by resection has its resection inliers among them; one kept only by
    two-view tracks made after a doubtful registration has none."""
    min_track = 3 if rec.num_reg_images() >= 3 else 2
    long_tracks = {pid for pid, p in rec.points3D.items() if p.track.length() >= min_track}
    return {rec.images[i].name: sum(1 for p in rec.images[i].points2D
                                    if p.has_point3D() and p.point3D_id in long_tracks)
            for i in rec.reg_image_ids()}


def deregister_weak_images(rec: "pycolmap.Reconstruction", min_points: int) -> dict[str, int]:
    """Deregister (in place) every registered image of ``rec`` with fewer than ``min_points``
    :func:`multiview_points` — e.g. a photo of another place that COLMAP's relaxed
    registration placed and then held with two-view tracks of wrong matches — so that it
    neither counts as registered nor makes its model the largest; returns
    ``{name: its multi-view points}``."""
    weak = {n: c for n, c in multiview_points(rec).items() if c < min_points}
    for image_id in list(rec.reg_image_ids()):
        if rec.images[image_id].name in weak:
            rec.deregister_frame(rec.images[image_id].frame_id)
    return weak


def _write_models(models: Mapping[int, "pycolmap.Reconstruction"], output_dir: Path,
                  min_image_points: int = 0) -> list[tuple[Path, dict]]:
    out = []
    for idx, rec in models.items():
        d = output_dir / str(idx)
        d.mkdir(exist_ok=True)
        weak = deregister_weak_images(rec, min_image_points) if min_image_points > 0 else {}
        rec.write(str(d))
        stats = model_stats(model_from_reconstruction(rec, d, with_points2D=False))
        out.append((d, {**stats, "weak_images": weak}))
    out.sort(key=lambda x: (-x[1]["num_reg_images"], -x[1]["num_points3D"], str(x[0])))
    return out


def incremental_mapping(database_path: str | Path, output_dir: str | Path,
                        image_dir: str | Path | None = None, options: Mapping | None = None,
                        image_names: list[str] | None = None, num_threads: int = 1,
                        seed: int | None = 0, verbose: bool = False,
                        progress: bool = False, min_image_points: int = 0
                        ) -> list[tuple[Path, dict]]:
    """COLMAP incremental mapping. Writes each model to ``output_dir/<k>/`` and COLMAP's log
    to ``output_dir/colmap.log`` (see :func:`mapping_log_summary`); returns
    ``[(model_dir, model_stats)]`` sorted by registered images (largest first); an empty
    list means no model could be built (COLMAP's silent failure made explicit). With
    ``min_image_points`` > 0, images registered with fewer 3D points are deregistered first
    (:func:`deregister_weak_images`; stats key ``weak_images``), so the stats and the order
    count only images the model's structure holds.

    With a ``seed`` and ``num_threads=1`` the result is a function of the database and the
    options only (identical run after run); more threads make COLMAP's multi-threaded parts
    (bundle adjustment, RANSAC) free to order their work differently."""
    opts = pipeline_options(options, num_threads, seed)
    if image_names:
        opts["image_names"] = list(image_names)
    output_dir = Path(output_dir)
    if output_dir.exists():
        shutil.rmtree(output_dir)
    output_dir.mkdir(parents=True)
    num_images = None
    if progress:
        with pycolmap.Database.open(str(database_path)) as db:
            num_images = db.num_images()
    set_seed(seed)
    with captured_log(output_dir / "colmap.log", verbose) as stderr_fd:
        with _progress_callbacks(stderr_fd, num_images) as callbacks:
            models = pycolmap.incremental_mapping(str(database_path), str(image_dir or output_dir),
                                                  str(output_dir), options=opts, **callbacks)
    return _write_models(models, output_dir, min_image_points)
