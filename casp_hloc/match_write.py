"""Stage 2 of match_pairs: raw store -> features + matches h5 files (rank 0 only).

The raw matches are merged into per-image keypoints (:mod:`casp_hloc.merge_keypoints`) written to
temporary files next to the outputs (copies of the outputs a run extends), which replace the
outputs in one journaled commit (:func:`casp_hloc.utils.io.commit`) only when both are complete.
The free space is checked first; any write error leaves the outputs and the raw store intact.
"""
from __future__ import annotations

import hashlib
import errno
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from . import __version__
from . import merge_keypoints as mk
from .match_job import REGISTRY_KEY, MatchJob
from .utils import h5, io, keypoint_sets
from .utils.raw_matches import RawReader, RawStore

logger = logging.getLogger("casp_hloc")

_IDS_PREFIX = "casp_ids_"  # the merge's keypoint-id spill files (merge_keypoints.IdsStore)


def write(job: MatchJob, store: RawStore) -> None:
    """Merge every pair of ``job`` from ``store`` into the outputs; removes the store after
    (unless ``keep_raw``)."""
    index = store.index()
    missing = [p for p in job.fed if p not in index]
    if missing:
        raise RuntimeError(f"{len(missing)} pairs have no raw results in {job.raw_dir} (a process "
                           "died?); rerun the same command to finish them")
    provenance = _provenance(job, store)
    for stale in job.raw_dir.glob(_IDS_PREFIX + "*.bin"):  # left by a merge that was killed
        stale.unlink()
    outputs = _Outputs(job, index)
    need = _space_needed(job, index, outputs.copies)
    _check_space(job, need)
    stats = outputs.merge(provenance, need)
    try:
        io.commit(job.journal, [(outputs.tmp_f, job.features), (outputs.tmp_m, job.matches)])
    except OSError:
        if not job.journal.exists():  # the journal never made it: nothing was replaced
            outputs.tmp_f.unlink(missing_ok=True)
            outputs.tmp_m.unlink(missing_ok=True)
        raise
    kps = np.array(list(stats["keypoints"].values()))
    # the files as they now are (an extended file holds more than this run's pairs and images)
    num_images, num_pairs = len(h5.list_h5_names(job.features)), len(h5.list_h5_names(job.matches))
    logger.info("Wrote %s (%d images; this run: %d images, %.0f keypoints/image) and %s (%d pairs; "
                "this run: %d pairs, %d matches, %.0f per pair).", job.features, num_images,
                len(kps), kps.mean() if len(kps) else 0, job.matches, num_pairs, len(job.pairs),
                stats["matches"], stats["matches"] / max(len(job.pairs), 1))
    if not job.conf["keep_raw"]:
        shutil.rmtree(job.raw_dir, ignore_errors=True)


def _provenance(job: MatchJob, store: RawStore) -> dict:
    """How the outputs are made; ``features_id`` names the features file (kept when extended)."""
    prov_f = (h5.read_provenance(job.existing) or {}) if job.existing is not None else {}
    features_id = prov_f.get("features_id") or hashlib.sha256(
        json.dumps([job.fingerprint, [list(p) for p in job.fed]]).encode()).hexdigest()[:16]
    meta = io.read_json(job.raw_dir / "meta.json", "raw store meta") or {}
    return {"fingerprint": job.fingerprint, "matcher_fingerprint": store.fingerprint,
            "weights": meta.get("weights"), "features_id": features_id,
            "conf": job.results_conf, "max_kps": job.max_kps, "casp_hloc": __version__}


def _space_needed(job: MatchJob, index, copies: Sequence[Path]) -> int:
    """Upper estimate of the bytes the merge writes: copies of the outputs it extends, the
    keypoint-id spill file, new keypoints and the (gzip-compressed) matches0 of every pair."""
    fixed, grown = job.fixed, job.grown
    num_obs: dict[str, int] = {}
    total = 0
    for a, b in job.fed:
        m = index[(a, b)].num_matches
        total += m
        num_obs[a] = num_obs.get(a, 0) + m
        num_obs[b] = num_obs.get(b, 0) + m
    kps = {n: (len(fixed[n][0]) if n in fixed else
               len(grown[n][0]) + num_obs[n] if n in grown else num_obs[n]) for n in num_obs}
    need = sum(p.stat().st_size for p in copies if p.exists())
    need += 8 * total                                  # ids spill file (int32 per side)
    need += 12 * sum(kps[n] for n in num_obs if n not in fixed)  # keypoints + scores
    need += sum(kps[a] for a, _ in job.fed)            # matches0 + scores0, ~8x compressed
    need += 4096 * (len(job.fed) + len(num_obs))       # groups, attributes, metadata
    return need


def _check_space(job: MatchJob, need: int) -> None:
    features, matches = job.features, job.matches
    free = io.free_bytes(matches.parent)
    if features.parent != matches.parent:
        free = min(free, io.free_bytes(features.parent))
    if free < need:
        raise OSError(f"Not enough free space to write {features} and {matches}: the merge needs "
                      f"about {io.human_bytes(need)}, {io.human_bytes(free)} available in "
                      f"{matches.parent}. Free some space and rerun (the raw matches in "
                      f"{job.raw_dir} are kept, nothing is recomputed).")


class _Outputs:
    """The two temporary outputs of one merge and the merge's callbacks into them; ``current``
    is the file being written (named when a write fails)."""

    def __init__(self, job: MatchJob, index):
        self.job, self.index = job, index
        self.tmp_f = job.features.with_name(job.features.name + ".tmp")
        self.tmp_m = job.matches.with_name(job.matches.name + ".tmp")
        self.copies = [final for final in (job.features, job.matches)
                       if final.exists() and (job.existing is not None or not job.overwrite)]
        self.refs = [index[k] for k in job.fed]
        self.current = self.tmp_f
        self.reader = self.ff = self.fm = None

    def merge(self, provenance: dict, need: int) -> dict:
        """Write both temporary files (fsync-ed); returns the merge's statistics. Raises one
        OSError naming the failing file; the outputs are unchanged then."""
        job = self.job
        self.reader = RawReader()
        try:
            self._start()
            with h5.open_h5(self.tmp_f, "a") as self.ff, h5.open_h5(self.tmp_m, "a") as self.fm:
                stats = self._merge()
                self.current = self.tmp_m
                if job.matches in self.copies:  # pairs stored before whose first image grew
                    num_kps = stats["keypoints"]
                    h5.pad_pairs_of(self.fm, {n: num_kps[n] for n in job.grown
                                              if num_kps.get(n, 0) > len(job.grown[n][0])})
                self.current = self.tmp_f
                h5.write_provenance(self.ff, provenance if job.registry is None else
                                    {**provenance, REGISTRY_KEY: list(job.registry)})
                indexed = {n for pair in h5.list_pairs(self.fm) or [] for n in pair}
                sets = keypoint_sets.keypoint_sets(self.ff, indexed)  # what the indices point at
                h5.write_provenance(self.fm, {**provenance, keypoint_sets.KEYPOINT_SETS: sets})
            io.fsync_file(self.tmp_f)
            io.fsync_file(self.tmp_m)
        except (OSError, RuntimeError) as err:
            self.tmp_f.unlink(missing_ok=True)
            self.tmp_m.unlink(missing_ok=True)
            raise self._write_error(err, need) from err
        finally:
            self.reader.close()
            self.ff = self.fm = None
        return stats

    def _start(self) -> None:
        """Fresh temporary files: copies of the outputs the run extends (left intact)."""
        for tmp, final in ((self.tmp_f, self.job.features), (self.tmp_m, self.job.matches)):
            self.current = tmp
            tmp.unlink(missing_ok=True)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final in self.copies:
                shutil.copyfile(final, tmp)

    def _merge(self) -> dict:
        job = self.job
        recs = [mk.PairRecord(a, b, self.index[(a, b)].num_matches, s)
                for (a, b), s in zip(job.fed, job.swapped)]
        scales: dict = {}
        for (a, b), ref in zip(job.fed, self.refs):
            scales.setdefault(a, ref.scale0)
            scales.setdefault(b, ref.scale1)
        fixed, grown = job.fixed, job.grown
        return mk.merge(recs, self.read_side, scales, self.write_features, self.write_matches,
                        conf=job.conf["merge"], max_kps=job.max_kps,
                        fixed={n: v[0] for n, v in fixed.items()} if fixed else None,
                        extend={n: v[:2] for n, v in grown.items()} if grown else None,
                        tmp_dir=job.raw_dir, queries_raw=job.queries_raw)

    # ------------------------------------------------------------------ mk.merge callbacks
    def read_side(self, p: int, side: int):
        kp0, kp1, sc = self.reader.read(self.refs[p])
        return (kp0 if side == 0 else kp1), sc

    def write_features(self, name: str, kpts, kp_scores) -> None:
        self.current = self.tmp_f
        job = self.job
        if name in job.fixed:
            if name in self.ff:
                return  # already in the (copied) output file, untouched
            kpts, kp_scores, size = job.fixed[name]
            size = size or job.sizes[name]
        elif name in job.grown:
            if len(kpts) == len(job.grown[name][0]):
                return  # nothing new: the copied group stays as it is
            size = job.grown[name][2] or job.sizes[name]
        else:
            size = job.sizes[name]
        if kp_scores is None:
            kp_scores = np.ones(len(kpts), np.float32)
        h5.write_features(self.ff, name, kpts, kp_scores, size,
                          image_digest=job.digests.get(name))

    def write_matches(self, a: str, b: str, m0, s0) -> None:
        self.current = self.tmp_m
        h5.write_matches(self.fm, a, b, m0, s0)

    def _write_error(self, err: Exception, need: int) -> OSError:
        # h5.open_h5 names the file it could not open: the cause holds the system's reason
        cause = err.__cause__ if isinstance(err.__cause__, OSError) else err
        code = getattr(cause, "errno", None)
        free = io.free_bytes(self.job.matches.parent)
        # HDF5 reports a full disk in its own words (e.g. "Disable slist on flush dest failure
        # failed"), the system's errno only deep inside the text, if at all
        if code is None and (io.is_disk_full(str(cause)) or free < need):
            code = errno.ENOSPC
        detail = os.strerror(code) if code else str(cause).split("\n")[0].split(" (")[0]
        matches = self.job.matches
        error = OSError(f"Writing {self.current} failed: {detail} "
                        f"({io.human_bytes(free)} free in "
                        f"{matches.parent}, about {io.human_bytes(need)} needed). The outputs are "
                        f"unchanged; the raw matches in {self.job.raw_dir} are kept: fix the cause "
                        "and rerun.")
        error.errno = code  # the message stays as written; the code tells a full disk
        return error
