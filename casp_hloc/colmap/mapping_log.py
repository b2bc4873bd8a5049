"""What COLMAP's incremental mapper reported, from its captured log (pure text, no pycolmap):
event counts, warnings and errors, and why a run built no model, in words."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

_LOG_EVENTS = {
    "initial_pairs_tried": "Registering initial image pair",
    "no_initial_pair": "Discarding reconstruction due to no initial pair",
    "bad_initial_pair": "Discarding reconstruction due to bad initial pair",
    "too_small": "Discarding reconstruction due to insufficient size",
    "kept": "Keeping successful reconstruction",
    "relaxations": "Relaxing the initialization constraints",
    "failed_registrations": "Could not register, trying another image",
    "no_images_with_matches": "No images with matches found in the database",
    "no_model": "Failed to create any sparse model",
}


def mapping_log_summary(path: str | Path) -> dict:
    """Counts of what COLMAP's incremental mapper reported in a log written by
    :func:`captured_log` (keys of ``_LOG_EVENTS``), plus its warning/error messages."""
    counts = dict.fromkeys(_LOG_EVENTS, 0)
    problems: list[str] = []
    path = Path(path)
    if path.is_file():
        with open(path, errors="replace") as fh:
            for line in fh:
                for key, text in _LOG_EVENTS.items():
                    if text in line:
                        counts[key] += 1
                if line[:1] in ("W", "E") and "] " in line:
                    msg = line.split("] ", 1)[1].strip()
                    if msg not in problems:
                        problems.append(msg)
    counts["messages"] = problems[:20]
    return counts


def mapping_failure_reason(summary: Mapping, options: Mapping | None = None) -> str:
    """COLMAP's reason (from :func:`mapping_log_summary`) why a mapping run built no model, or
    no large one, in words, with the thresholds involved (``options``: the mapper options)."""
    m = dict((options or {}).get("mapper", {}))
    tri = dict((options or {}).get("triangulation", {}))
    inl = m.get("init_min_num_inliers", 100)
    ang = m.get("init_min_tri_angle", 16.0)
    pose = m.get("abs_pose_min_num_inliers", 30)
    parts = []
    if summary.get("no_images_with_matches"):
        parts.append(f"no image has {options.get('min_num_matches', 15) if options else 15} or "
                     "more verified matches with another (mapper.min_num_matches)")
    if summary.get("bad_initial_pair"):
        two_view = (" (two-view tracks were ignored: triangulation.ignore_two_view_tracks; with "
                    "2 images every track is two-view)" if tri.get("ignore_two_view_tracks", True)
                    else "")
        parts.append(f"{summary['bad_initial_pair']} initial pair(s) were tried and rejected as "
                     f"'bad initial pair': after triangulating the pair (points need a "
                     f"triangulation angle >= mapper.init_min_tri_angle={ang:g} deg, halved by "
                     f"COLMAP's relaxations) and bundle adjustment, fewer than "
                     f"mapper.abs_pose_min_num_inliers={pose} points were left{two_view}")
    if summary.get("no_initial_pair") and not summary.get("initial_pairs_tried"):
        parts.append(f"no initial image pair passed mapper.init_min_num_inliers={inl} verified "
                     f"inliers and a median triangulation angle >= mapper.init_min_tri_angle="
                     f"{ang:g} deg (COLMAP relaxed both by half, twice)")
    if summary.get("too_small"):
        parts.append(f"{summary['too_small']} model(s) were discarded as smaller than "
                     "min_model_size")
    if summary.get("failed_registrations"):
        parts.append(f"{summary['failed_registrations']} image registration(s) failed (fewer "
                     f"than mapper.abs_pose_min_num_inliers={pose} PnP inliers within "
                     f"mapper.abs_pose_max_error={m.get('abs_pose_max_error', 12.0):g} px)")
    if not parts:
        parts.append("COLMAP reported no reason")
    return "; ".join(parts)
