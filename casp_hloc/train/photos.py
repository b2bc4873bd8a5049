"""Build the folder of training photos: ``python -m casp_hloc.train.photos --out DIR``.

Two sources, both freely licensed (see the model card, ``casp_hloc/weights/README.md``):

- ``--photos_cc``: a folder with ``images/`` (e.g. the ``train_photos_cc`` reference photos), copied as is;
- ``--debian_list``: a ``debian_photos.tsv`` (``package version path width height bytes license``,
  ``#`` comments) naming photographs inside Debian packages. The packages are read from
  ``--deb_dir`` (``*.deb`` files; ``--download`` fetches the missing ones with ``apt-get download``),
  unpacked with ``dpkg-deb -x``, and each listed file is written as ``deb_<last 4 path parts>.jpg``:
  grayscale (the trainer reads grayscale), downscaled to ``--max_side`` pixels (area filter),
  JPEG quality 92. This reproduces byte for byte the corpus the shipped weights were trained on.

Files already in ``--out`` are kept (an interrupted build resumes); each file is written through a
temporary name, so a partial file never stays behind.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2

from ..utils.cli import parse_args, run as run_cli_main
from ..utils.image import write_image

logger = logging.getLogger("casp_hloc")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def read_debian_list(path: Path) -> list[tuple[str, str]]:
    """``(package, path inside the package)`` rows of a ``debian_photos.tsv``."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split("\t")
        if len(parts) < 3 or not parts[2].startswith("/"):
            raise ValueError(f"{path}:{n}: expected 'package<TAB>version<TAB>/path/in/package ...', got {line!r}")
        rows.append((parts[0], parts[2]))
    return rows


def debian_name(path_in_package: str) -> str:
    """Output file name of a packaged photo: ``deb_`` + its last 4 path parts, '/' and '.' -> '_'."""
    parts = [p for p in path_in_package.split("/") if p][-4:]
    return "deb_" + "_".join(parts).replace(".", "_") + ".jpg"


def downscale(image, max_side: int):
    s = max_side / max(image.shape[:2])
    if s >= 1:
        return image
    size = (round(image.shape[1] * s), round(image.shape[0] * s))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _find_deb(deb_dir: Path, package: str) -> Path | None:
    found = sorted(deb_dir.glob(f"{package}_*.deb"))
    return found[-1] if found else None


def main(out: Path, photos_cc: Path | None = None, debian_list: Path | None = None,
         deb_dir: Path | None = None, download: bool = False, max_side: int = 1600) -> Path:
    """Fill ``out`` with the training photos of the given sources; returns ``out``."""
    if photos_cc is None and debian_list is None:
        raise ValueError("Give --photos_cc and/or --debian_list")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_new = 0
    if photos_cc is not None:
        src = Path(photos_cc) / "images"
        if not src.is_dir():
            raise FileNotFoundError(f"{photos_cc} has no images/ folder (expected the train_photos_cc layout: images/, manifest.csv, debian_photos.tsv)")
        for f in sorted(src.iterdir()):
            if f.suffix.lower() in IMAGE_SUFFIXES and not (out / f.name).exists():
                tmp = out / (f.name + ".tmp")
                shutil.copyfile(f, tmp)
                os.replace(tmp, out / f.name)
                n_new += 1
    if debian_list is not None:
        rows = [r for r in read_debian_list(debian_list) if not (out / debian_name(r[1])).exists()]
        deb_dir = Path(deb_dir) if deb_dir is not None else out.parent / "debs"
        deb_dir.mkdir(parents=True, exist_ok=True)
        packages = sorted({p for p, _ in rows})
        missing = [p for p in packages if _find_deb(deb_dir, p) is None]
        if missing and download:
            logger.info("apt-get download %s (into %s)", " ".join(missing), deb_dir)
            subprocess.run(["apt-get", "download", *missing], cwd=deb_dir, check=True)
            missing = [p for p in packages if _find_deb(deb_dir, p) is None]
        if missing:
            raise FileNotFoundError(f"No .deb in {deb_dir} for: {', '.join(missing)}. Pass --download (runs "
                                    "'apt-get download'; 'apt-get update' first) or put the files there.")
        with tempfile.TemporaryDirectory() as tmp:
            for package in packages:
                root = Path(tmp) / package
                subprocess.run(["dpkg-deb", "-x", str(_find_deb(deb_dir, package)), str(root)], check=True)
                for _, inner in (r for r in rows if r[0] == package):
                    f = root / inner.lstrip("/")
                    image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                    if image is None:
                        raise FileNotFoundError(f"{package}: {inner} is missing from the package or not an image "
                                                f"(listed in {debian_list})")
                    write_image(out / debian_name(inner), downscale(image, max_side), jpeg_quality=92)
                    n_new += 1
    total = sum(1 for f in out.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    logger.info("%s: %d photos (%d new)", out, total, n_new)
    return out


def cli(argv=None) -> Path:
    p = argparse.ArgumentParser(prog="python -m casp_hloc.train.photos", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="folder to fill (the trainer's --data_dir)")
    p.add_argument("--photos_cc", type=Path, default=None, help="folder with images/ (train_photos_cc)")
    p.add_argument("--debian_list", type=Path, default=None, help="debian_photos.tsv")
    p.add_argument("--deb_dir", type=Path, default=None, help="folder of .deb files (default: OUT/../debs)")
    p.add_argument("--download", action="store_true", help="apt-get download the missing packages")
    p.add_argument("--max_side", type=int, default=1600, help="downscale packaged photos to this long side")
    args = parse_args(p, argv)
    out = main(**vars(args))
    print(out)
    return out


if __name__ == "__main__":
    run_cli_main(cli)
