"""VisualSfM NVM models (``NVM_V3``): reader, writer and the camera conventions, in numpy.

The Aachen Day-Night v1.0 reference model (``3D-models/aachen_cvpr2018_db.nvm``) and the
Cambridge Landmarks scenes (``reconstruction.nvm``) are distributed in this format; the
conversion to a COLMAP model is :mod:`casp_hloc.colmap_from_nvm`.

File layout (VisualSfM's documentation of the NVM format; hloc's ``colmap_from_nvm`` reads the
same file)::

    NVM_V3
    <number of cameras>
    <file name> <focal length> <qw qx qy qz> <Cx Cy Cz> <radial distortion> 0
    ...
    <number of points>
    <X Y Z> <R G B> <number of measurements> <image index> <feature index> <x> <y> ...
    ...
    [<number of cameras of a further model> ... ; 0 ends the file]

Conventions (each checked by the tests by reprojecting a model's own observations):

* the quaternion (w, x, y, z) is the rotation ``R`` of cam_from_world; the next three numbers
  are the camera **centre** ``C`` (so ``t = -R C``), not a translation;
* measurements are pixels relative to the image centre (the principal point): ``x`` right,
  ``y`` down; the pixel is ``centre + (x, y)`` with the centre at ``(W/2, H/2)`` in COLMAP's
  convention (pixel centres at +0.5);
* the radial distortion ``r`` is VisualSfM's *measurement* distortion in normalised units: a
  measurement ``m`` undistorts as ``u = m (1 + r |m|^2 / f^2)`` and ``u / f = (X/Z, Y/Z)``.
  COLMAP's SIMPLE_RADIAL runs the other way (distorted = undistorted ``(1 + k |n|^2)`` in
  normalised units ``n``), so ``k = -r`` is only a first-order match (COLMAP's own NVM
  import uses it); :func:`colmap_camera` fits ``k`` over the radii of the image instead, and
  RADIAL's ``k1, k2`` where one coefficient cannot follow (strong distortion).

File names may not contain whitespace (VisualSfM writes ``"`` for a space since 0.5.7; such
names are read back with the ``"`` turned into a space and refused by the pipelines' pairs
files). Only the first model of a file is read (a warning names any further one).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..utils import io
from ..utils.poses import qvec_to_rotmat, rotmat_to_qvec

logger = logging.getLogger("casp_hloc")

HEADER = "NVM_V3"


@dataclass
class NVMCamera:
    """One camera (image) of an NVM model: cam_from_world ``R`` (3,3), centre ``C`` (3,),
    focal length ``focal`` (px) and VisualSfM's measurement distortion ``radial``."""
    name: str
    focal: float
    R: np.ndarray
    center: np.ndarray
    radial: float = 0.0

    @property
    def t(self) -> np.ndarray:
        """The translation of cam_from_world, ``-R C``."""
        return -self.R @ self.center


@dataclass
class NVMModel:
    """An NVM model: cameras, points ``xyz`` (P,3) and ``rgb`` (P,3) uint8, and the observations
    as flat arrays (M,): ``obs_point`` (point index), ``obs_image`` (camera index),
    ``obs_feature`` (feature index in that image), ``obs_xy`` (M,2) centred measurements."""
    cameras: list[NVMCamera]
    xyz: np.ndarray
    rgb: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray
    obs_feature: np.ndarray
    obs_xy: np.ndarray

    @property
    def num_points(self) -> int:
        return len(self.xyz)


# ----------------------------------------------------------------------------- conventions
def undistort_measurements(m: np.ndarray, focal: float, radial: float) -> np.ndarray:
    """VisualSfM's undistortion of centred measurements ``m`` (N,2): ``m (1 + r |m|^2 / f^2)``."""
    m = np.asarray(m, np.float64).reshape(-1, 2)
    return m * (1.0 + radial * np.sum(m * m, axis=1, keepdims=True) / focal ** 2)


def project(camera: NVMCamera, xyz: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Centred measurements (N,2) of world points ``xyz`` (N,3) in ``camera`` under the NVM
    model (the undistortion inverted by Newton steps on the radius), and the depths (N,)."""
    X = (np.asarray(xyz, np.float64).reshape(-1, 3) @ camera.R.T) + camera.t
    z = X[:, 2]
    u = camera.focal * X[:, :2] / z[:, None]  # undistorted, pixels
    if camera.radial == 0.0:
        return u, z
    ru = np.linalg.norm(u, axis=1)
    c = camera.radial / camera.focal ** 2
    rm = ru.copy()  # solve rm (1 + c rm^2) = ru
    for _ in range(iterations):
        rm = rm - (rm * (1 + c * rm * rm) - ru) / (1 + 3 * c * rm * rm)
    scale = np.divide(rm, ru, out=np.ones_like(ru), where=ru > 0)
    return u * scale[:, None], z


def radial_from_nvm(focal: float, radial: float, width: int, height: int, terms: int = 1,
                    samples: int = 200) -> tuple[np.ndarray, float]:
    """COLMAP's radial coefficients for an NVM camera: ``k`` (SIMPLE_RADIAL, ``terms=1``) or
    ``k1, k2`` (RADIAL, ``terms=2``) of ``distorted = n (1 + k1 |n|^2 + k2 |n|^4)``, fitted by
    least squares over measurement radii from 0 to the image's half diagonal, and the largest
    pixel error of the fit there: ``(coefficients (terms,), max_error_px)``. ``r = 0`` gives
    zeros exactly."""
    if radial == 0.0:
        return np.zeros(terms), 0.0
    d = np.linspace(0.0, 0.5 * np.hypot(width, height), samples)[1:] / focal  # distorted, normalised
    u = d * (1.0 + radial * d * d)  # undistorted, normalised
    A = np.stack([u ** (2 * j + 3) for j in range(terms)], axis=1)
    coef = np.linalg.lstsq(A, d - u, rcond=None)[0]
    err = focal * np.max(np.abs(u + A @ coef - d))
    return coef, float(err)


def colmap_camera(focal: float, radial: float, width: int, height: int,
                  max_fit_error: float = 0.1) -> tuple[dict, float]:
    """The COLMAP camera of an NVM camera of that image size (principal point at the centre):
    SIMPLE_RADIAL with a fitted ``k``, or RADIAL (``k1, k2``) when one coefficient misses
    VisualSfM's distortion by more than ``max_fit_error`` px somewhere in the image (strong
    distortion); returns ``(camera dict, max fit error px)``."""
    coef, err = radial_from_nvm(focal, radial, width, height, terms=1)
    model = "SIMPLE_RADIAL"
    if err > max_fit_error:
        coef, err = radial_from_nvm(focal, radial, width, height, terms=2)
        model = "RADIAL"
    params = np.concatenate([[focal, width / 2.0, height / 2.0], coef])
    return {"model": model, "width": int(width), "height": int(height), "params": params}, err


# ----------------------------------------------------------------------------- reader
class _Tokens:
    """The whitespace-separated tokens of a text file with their line numbers, read lazily."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fh = open(self.path, encoding="utf-8-sig")
        self.lineno = 0

    def line(self, what: str) -> list[str]:
        """The next non-blank line's tokens (EOF is an error naming ``what``)."""
        for raw in self._fh:
            self.lineno += 1
            tokens = raw.split()
            if tokens:
                return tokens
        raise ValueError(f"{self.path}: the file ends before {what} (truncated?)")

    def maybe_line(self) -> list[str] | None:
        for raw in self._fh:
            self.lineno += 1
            tokens = raw.split()
            if tokens:
                return tokens
        return None

    def error(self, text: str) -> ValueError:
        return ValueError(f"{self.path}:{self.lineno}: {text}")

    def count(self, what: str) -> int:
        tokens = self.line(what)
        if len(tokens) != 1 or not tokens[0].isdigit():
            raise self.error(f"expected the number of {what}, got {' '.join(tokens)[:80]!r}")
        return int(tokens[0])

    def close(self) -> None:
        self._fh.close()


def _camera(tokens: list[str], t: _Tokens) -> NVMCamera:
    if len(tokens) != 11:
        raise t.error(f"expected a camera '<name> <focal> <qw qx qy qz> <Cx Cy Cz> <radial> 0' "
                      f"(11 fields), got {len(tokens)}")
    try:
        values = np.array([float(v) for v in tokens[1:]], np.float64)
    except ValueError:
        raise t.error(f"non-numeric field in camera {tokens[0]!r}") from None
    focal, q, center, radial = values[0], values[1:5], values[5:8], values[8]
    if not np.all(np.isfinite(values)) or focal <= 0:
        raise t.error(f"camera {tokens[0]!r}: focal length must be positive and every value "
                      f"finite, got focal {focal}")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise t.error(f"camera {tokens[0]!r}: the quaternion is not a unit quaternion "
                      f"(norm {norm:.6f})")
    return NVMCamera(tokens[0].replace('"', " "), float(focal), qvec_to_rotmat(q / norm),
                     center, float(radial))


def _open(path: str | Path) -> _Tokens:
    """The tokens of an NVM file after its header, which must be a plain ``NVM_V3``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"NVM file does not exist: {path}")
    t = _Tokens(path)
    head = t.maybe_line() or [""]
    if head[0] != HEADER:
        t.close()
        raise t.error(f"not an NVM file: the first line must start with {HEADER}, got "
                      f"{' '.join(head)[:60]!r}")
    if len(head) > 1:
        t.close()
        raise t.error(f"{' '.join(head)!r}: only plain {HEADER} files are supported (a "
                      "calibration such as FixedK changes the measurement convention)")
    return t


def read_nvm(path: str | Path, skip_points: bool = False) -> NVMModel:
    """Read the first model of an NVM file; every malformed line raises ValueError naming
    ``path:line`` (a wrong header, counts, field counts, non-numbers, image indices out of
    range, a truncated file)."""
    t = _open(path)
    try:
        n_cam = t.count("cameras")
        cameras = [_camera(t.line(f"camera {i + 1} of {n_cam}"), t) for i in range(n_cam)]
        n_pts = t.count("points")
        xyz = np.zeros((0 if skip_points else n_pts, 3))
        rgb = np.zeros((len(xyz), 3), np.uint8)
        obs: list[np.ndarray] = []
        for i in range(len(xyz)):
            tok = t.line(f"point {i + 1} of {n_pts}")
            try:
                n_obs = int(tok[6])
                head7 = [float(v) for v in tok[:6]]
                meas = np.array(tok[7:], np.float64).reshape(-1, 4) if len(tok) > 7 else np.zeros((0, 4))
            except (ValueError, IndexError):
                raise t.error(f"point {i + 1}: expected '<X Y Z> <R G B> <n> (<image> <feature> "
                              "<x> <y>) x n' with numbers") from None
            if len(tok) != 7 + 4 * n_obs or n_obs < 1:
                raise t.error(f"point {i + 1}: {n_obs} measurements announced, "
                              f"{(len(tok) - 7) / 4:g} given")
            xyz[i], rgb[i] = head7[:3], np.clip(head7[3:], 0, 255)
            obs.append(np.column_stack([np.full(n_obs, i), meas]))
        if not skip_points:
            rest = t.maybe_line()
            if rest is not None and rest != ["0"]:
                logger.warning("%s:%d: the file holds further models after the first; only the "
                               "first (%d cameras, %d points) is read", path, t.lineno, n_cam, n_pts)
    finally:
        t.close()
    o = np.concatenate(obs) if obs else np.zeros((0, 5))
    model = NVMModel(cameras, xyz, rgb, o[:, 0].astype(np.int64), o[:, 1].astype(np.int64),
                     o[:, 2].astype(np.int64), o[:, 3:5].copy())
    bad = (model.obs_image < 0) | (model.obs_image >= n_cam) | (model.obs_feature < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{path}: point {model.obs_point[k] + 1} has a measurement in image "
                         f"{model.obs_image[k]} / feature {model.obs_feature[k]}, but the model "
                         f"has {n_cam} cameras (indices 0..{n_cam - 1}) and features from 0")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"{path}: camera names repeat: {', '.join(dup[:5])}")
    return model


def read_counts(path: str | Path) -> tuple[int, int]:
    """``(cameras, points)`` of the first model of an NVM file, reading only up to the point
    count (a layout check before the full read)."""
    t = _open(path)
    try:
        n_cam = t.count("cameras")
        for i in range(n_cam):
            t.line(f"camera {i + 1} of {n_cam}")
        return n_cam, t.count("points")
    finally:
        t.close()


# ----------------------------------------------------------------------------- writer
def write_nvm(path: str | Path, model: NVMModel) -> Path:
    """Write ``model`` as an ``NVM_V3`` file (atomically and durably), the first model then
    ``0`` (the end of the file, as VisualSfM writes it)."""
    lines = [HEADER, "", str(len(model.cameras))]
    for c in model.cameras:
        if any(ch.isspace() for ch in c.name):
            raise ValueError(f"NVM camera name {c.name!r} contains whitespace")
        q = rotmat_to_qvec(c.R)
        lines.append(" ".join([c.name, repr(float(c.focal))] + [repr(float(v)) for v in q]
                              + [repr(float(v)) for v in c.center] + [repr(float(c.radial)), "0"]))
    lines += ["", str(model.num_points)]
    order = np.argsort(model.obs_point, kind="stable")
    starts = np.searchsorted(model.obs_point[order], np.arange(model.num_points + 1))
    for i in range(model.num_points):
        sel = order[starts[i]:starts[i + 1]]
        fields = [repr(float(v)) for v in model.xyz[i]] + [str(int(v)) for v in model.rgb[i]]
        fields.append(str(len(sel)))
        for k in sel:
            fields += [str(int(model.obs_image[k])), str(int(model.obs_feature[k])),
                       repr(float(model.obs_xy[k, 0])), repr(float(model.obs_xy[k, 1]))]
        lines.append(" ".join(fields))
    lines += ["", "0", ""]
    return io.write_text(path, "\n".join(lines))
