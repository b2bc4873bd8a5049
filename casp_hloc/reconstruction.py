"""hloc's ``reconstruction.main``, argument for argument, over :mod:`casp_hloc.reconstruct`.

    from casp_hloc import reconstruction
    model = reconstruction.main(sfm_dir, images, sfm_pairs, features, matches,
                                camera_mode=pycolmap.CameraMode.SINGLE)

For hloc's SfM notebooks: features and matches made before (by ``match_pairs``, or any
hloc-format files), the model written into ``sfm_dir`` (with ``summary.json``), returned as a
``pycolmap.Reconstruction`` (:class:`casp_hloc.colmap.Reconstruction`, which also stands for
``sfm_dir``). The steps, retries and records are :mod:`casp_hloc.reconstruct`'s.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from . import colmap, reconstruct
from .conf import merge

_IMAGE_OPTIONS = ("camera_model", "camera_params")  # pycolmap ImageReaderOptions we take


def main(sfm_dir: Path, image_dir: Path, pairs: Path, features: Path, matches: Path,
         camera_mode: Any = "auto", verbose: bool = False,
         skip_geometric_verification: bool = False, min_match_score: float | None = None,
         image_list: list[str] | Path | None = None, image_options: dict | None = None,
         mapper_options: dict | None = None, conf: dict | None = None,
         overwrite: bool = False) -> colmap.Reconstruction:
    """Incremental SfM of ``features``/``matches`` of ``pairs`` into ``sfm_dir``.

    Args (hloc's): ``camera_mode`` a ``pycolmap.CameraMode`` or its name; ``image_list`` the
    images to use (default: all of ``image_dir``); ``image_options`` pycolmap ImageReaderOptions,
    of which ``camera_model`` and ``camera_params`` apply (others are refused by name);
    ``mapper_options`` COLMAP IncrementalPipelineOptions, merged into ``conf["mapper"]``.
    ``conf`` overrides :data:`casp_hloc.reconstruct.confs` ``["casp_sfm"]`` (the matcher part is
    unused: the matches are given)."""
    sfm_dir = Path(sfm_dir)
    options = dict(image_options or {})
    unknown = sorted(set(options) - set(_IMAGE_OPTIONS))
    if unknown:
        raise ValueError(f"image_options: unsupported option(s) {', '.join(unknown)} "
                         f"(supported: {', '.join(_IMAGE_OPTIONS)})")
    conf = merge(reconstruct.confs["casp_sfm"], conf or {})
    conf["skip_geometric_verification"] = bool(skip_geometric_verification)
    if min_match_score is not None:
        conf["min_match_score"] = float(min_match_score)
    if mapper_options:
        conf["mapper"] = merge(conf["mapper"], mapper_options)
    params = options.get("camera_params")
    if params is not None and not isinstance(params, str):
        params = ",".join(str(float(v)) for v in params)
    return reconstruct.main(image_dir, sfm_dir.parent, pairs=pairs, conf=conf,
                            camera_mode=camera_mode,
                            camera_model=options.get("camera_model", "SIMPLE_RADIAL"),
                            camera_params=params, image_list=image_list, features=features,
                            matches=matches, overwrite=overwrite, verbose=verbose,
                            sfm_dir=sfm_dir)
