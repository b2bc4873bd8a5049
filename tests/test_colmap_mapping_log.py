"""casp_hloc.colmap.mapping_log: counting the mapper's events in its log and explaining a failure
(pure text; the end-to-end cases, with COLMAP's real log, are in test_reconstruct.py)."""
from casp_hloc.colmap import mapping_failure_reason, mapping_log_summary

LOG = """\
I1222 05:00:00 1 mapper.cc:1] Registering initial image pair #1 and #2
W1222 05:00:01 1 mapper.cc:2] Discarding reconstruction due to bad initial pair
W1222 05:00:02 1 mapper.cc:2] Discarding reconstruction due to bad initial pair
E1222 05:00:03 1 mapper.cc:3] Failed to create any sparse model
"""


def test_summary_counts_events_and_keeps_each_message_once(tmp_path):
    (tmp_path / "colmap.log").write_text(LOG)
    s = mapping_log_summary(tmp_path / "colmap.log")
    assert s["initial_pairs_tried"] == 1 and s["bad_initial_pair"] == 2 and s["no_model"] == 1
    assert s["kept"] == 0
    assert s["messages"] == ["Discarding reconstruction due to bad initial pair",
                             "Failed to create any sparse model"]
    assert mapping_log_summary(tmp_path / "missing.log")["messages"] == []


def test_failure_reason_names_the_thresholds():
    reason = mapping_failure_reason({"bad_initial_pair": 2},
                                    {"mapper": {"abs_pose_min_num_inliers": 7}})
    assert "2 initial pair(s)" in reason and "abs_pose_min_num_inliers=7" in reason
    assert "ignore_two_view_tracks" in reason
    assert "min_num_matches" in mapping_failure_reason({"no_images_with_matches": 1})
    assert mapping_failure_reason({}) == "COLMAP reported no reason"
