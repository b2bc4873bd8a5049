"""What one match_pairs run does (:class:`MatchJob`) and the checks of existing outputs it is
planned from.

Existing outputs are extended, never silently mixed: a matches file whose pairs index another (or
a missing) features file, or outputs made with another conf, are refused before any work.

Which images keep their keypoints (hloc's meaning of adding pairs to outputs): every image already
in the output features file stays fixed, so each matches file made with it (a model triangulated
from it) stays valid; with ``extend_keypoints`` such images gain appended keypoints instead. With
``overwrite`` the call's pairs are recomputed, and so are the keypoints of the images that no
other stored pair uses (:func:`renewed_images`); everything else is kept.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from .utils import h5
from .utils.distributed import Dist

logger = logging.getLogger("casp_hloc")

# not in the fingerprint: how a run is executed, or how it adds to existing outputs
RUNTIME_KEYS = ("batch_size", "num_workers", "num_threads", "keep_raw", "extend_keypoints",
                "encoder_cache_mb")
REGISTRY_KEY = "matches_files"  # features provenance: the matches files that index the file

Pair = tuple[str, str]


@dataclass(frozen=True)
class MatchJob:
    """The state of one run, from the pairs to the files it writes.

    ``pairs`` are the pairs to match in the pairs file's order (they name the matches keys);
    ``fed`` the same pairs as fed to CasP (lattice image first, see :func:`fed_order`).
    """
    pairs: tuple[Pair, ...]
    fed: tuple[Pair, ...]
    sizes: Mapping[str, tuple[int, int]]  # (width, height) of every image of the pairs
    fixed: Mapping[str, tuple]   # (keypoints, scores, size) never changed: features_ref images
                                 # and, unless extend_keypoints, those of the output features file
    grown: Mapping[str, tuple]   # extend_keypoints: output features file images, kept + extended
    queries_raw: bool            # images without keypoints keep raw points (features_ref given)
    image_dir: Path
    features: Path               # the outputs
    matches: Path
    existing: Path | None        # the features file this run extends (None: written anew)
    registry: tuple[str, ...] | None  # the matches files indexing the features file afterwards
    raw_dir: Path                # the raw store (resume state), next to the matches file
    journal: Path                # the commit journal of the final replace
    conf: Mapping[str, Any]      # the full match_pairs conf
    max_kps: int | None          # keypoint cap per image (None: no cap)
    fingerprint: str             # of everything that changes the results
    overwrite: bool              # replace raw results / outputs of another conf
    dist: Dist                   # this process's rank in the run
    digests: Mapping[str, str] = field(default_factory=dict)  # image file SHA-1s (recorded)

    @property
    def swapped(self) -> list[bool]:
        """Per pair, whether CasP is fed it reversed."""
        return [f != p for f, p in zip(self.fed, self.pairs)]

    @property
    def results_conf(self) -> dict:
        """The conf entries that change results (recorded in the outputs' provenance)."""
        return {k: v for k, v in self.conf.items() if k not in RUNTIME_KEYS}


def fed_order(pairs: Sequence[Pair], has_keypoints: set[str]) -> list[Pair]:
    """Feed an image with keypoints first (CasP's lattice side), else keep the file order."""
    return [(b, a) if (b in has_keypoints and a not in has_keypoints) else (a, b)
            for a, b in pairs]


def ref_paths(features_ref) -> list[Path]:
    """``features_ref`` (None, a path or a list of paths) as a list of paths."""
    if features_ref is None:
        return []
    return [Path(p) for p in (features_ref if isinstance(features_ref, (list, tuple))
                              else [features_ref])]


def pairs_to_match(pairs: Sequence[Pair], features: Path, matches: Path,
                   overwrite: bool) -> list[Pair]:
    """The pairs not yet in ``matches`` (all with ``overwrite``), after checking that the pairs
    already there index ``features``."""
    done = set() if overwrite or not matches.exists() else h5.stored_pairs(matches, pairs)
    if not overwrite:
        check_outputs_agree(features, matches, pairs, done)
    if done:
        logger.info("%d of %d pairs are already in %s", len(done), len(pairs), matches)
    return [p for i, p in enumerate(pairs) if i not in done]


def check_provenance(path: Path, conf_fp: str, overwrite: bool) -> None:
    """Refuse an existing output made with another conf/weights (unless ``overwrite``)."""
    if overwrite or not path.exists():
        return
    prov = h5.read_provenance(path)
    if prov is not None and prov.get("fingerprint") != conf_fp:
        raise ValueError(
            f"{path} was made with another conf/weights (fingerprint {prov.get('fingerprint')}, "
            f"weights {prov.get('weights')}; this run: {conf_fp}). Rerun with --overwrite to "
            "replace it, or choose another --export_dir / output name.")


def check_outputs_agree(features: Path, matches: Path, pairs: Sequence[Pair],
                        done: set[int]) -> None:
    """The pairs already in ``matches`` index the keypoints of ``features``: refuse a matches file
    made with another (or a missing) features file instead of skipping its pairs."""
    if not matches.exists():
        return
    if not (done or h5.has_groups(matches)):
        return
    hint = ("give the features file it was made with (--features), another --matches / "
            "--export_dir, or --overwrite to recompute both")
    if not features.exists():
        raise ValueError(f"{matches} holds matches that index the keypoints of a features file, "
                         f"but {features} does not exist: {hint}")
    prov_f, prov_m = h5.read_provenance(features) or {}, h5.read_provenance(matches) or {}
    fid_f, fid_m = prov_f.get("features_id"), prov_m.get("features_id")
    if fid_f is not None and fid_m is not None and fid_f != fid_m:
        raise ValueError(f"{matches} was made with another features file than {features} "
                         f"(features id {fid_m}, that file's: {fid_f}): {hint}")
    names = sorted({n for i in done for n in pairs[i]})
    with h5.open_h5(features) as ff:
        lacking = [n for n in names if not h5.has_keypoints(ff, n)]
    if lacking:
        raise ValueError(f"{matches} holds pairs of {len(lacking)} image(s) that have no keypoints "
                         f"in {features} (e.g. {', '.join(lacking[:5])}): {hint}")


def renewed_images(features: Path, matches: Path, pairs: Sequence[Pair]) -> set[str]:
    """With overwrite: the images of ``pairs`` already in ``features`` whose keypoints may be
    recomputed, i.e. that no stored pair outside ``pairs`` uses, in ``matches`` or in any other
    matches file the features file records as indexing it. Nothing is renewed when that record
    is missing (a file written by hloc or an older casp_hloc): keypoints other files may index
    are never changed silently."""
    if not features.exists():
        return set()
    registry = (h5.read_provenance(features) or {}).get(REGISTRY_KEY)
    if registry is None:
        return set()
    in_call = {n for p in pairs for n in p}
    call_keys = {frozenset(p) for p in pairs}
    with h5.open_h5(features) as ff:
        candidates = {n for n in in_call if h5.has_keypoints(ff, n)}
    this = matches.resolve()
    others = {(features.parent / r).resolve() for r in registry} - {this}
    used: set[str] = set()
    for path in [this, *sorted(others)]:
        if not path.exists():
            continue  # a matches file removed since: its pairs are gone
        stored = h5.list_pairs(path)
        if stored is None:
            return set()
        used.update(n for p in stored if path != this or frozenset(p) not in call_keys
                    for n in p)
    return candidates - used


def registry_after(job_existing: Path | None, features: Path, matches: Path) -> tuple[str, ...] | None:
    """The matches files (relative to the features file's folder) that index ``features`` once
    this run writes ``matches``; None when an extended file does not record them."""
    if job_existing is not None:
        prev = (h5.read_provenance(job_existing) or {}).get(REGISTRY_KEY)
        if prev is None:
            return None
    else:
        prev = []
    rel = os.path.relpath(matches.absolute(), features.absolute().parent)
    return tuple(sorted(set(prev) | {rel}))
