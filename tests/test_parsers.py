import logging

import numpy as np
import pytest

from casp_hloc.utils.parsers import parse_image_list, parse_image_lists, parse_pairs, parse_retrieval


def test_parse_pairs_dedup_warns(tmp_path, caplog):
    path = tmp_path / "pairs.txt"
    path.write_text("a.jpg b.jpg\n\nb.jpg a.jpg\nc/d.jpg a.jpg\na.jpg a.jpg\na.jpg  b.jpg\n"
                    "c/d.jpg b.jpg")  # no trailing newline, like some shipped files
    with caplog.at_level(logging.WARNING, logger="casp_hloc"):
        pairs = parse_pairs(path)
    assert pairs == [("a.jpg", "b.jpg"), ("c/d.jpg", "a.jpg"), ("c/d.jpg", "b.jpg")]
    text = caplog.text
    assert "2 duplicate" in text and "1 self" in text and "line 3" in text


def test_parse_pairs_errors(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("a b\nname with space.jpg c.jpg\n")
    with pytest.raises(ValueError, match=r"bad.txt:2"):
        parse_pairs(bad)
    empty = tmp_path / "empty.txt"
    empty.write_text("\n\n")
    with pytest.raises(ValueError, match="empty.txt contains no pairs"):
        parse_pairs(empty)
    assert parse_pairs(empty, allow_empty=True) == []
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        parse_pairs(tmp_path / "nope.txt")


def test_parse_retrieval_ordered(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text("q2 d9\nq1 d1\nq2 d3\nq2 d9\n")
    ret = parse_retrieval(path)
    assert list(ret) == ["q2", "q1"] and ret["q2"] == ["d9", "d3"]


def test_parse_image_list(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text("# comment\nquery/a.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 -0.03\n\n"
                    "b.jpg PINHOLE 640 480 500 501 320 240\n")
    images = parse_image_list(path)
    assert [n for n, _ in images] == ["query/a.jpg", "b.jpg"]
    cam = images[0][1]
    assert cam["model"] == "SIMPLE_RADIAL" and (cam["width"], cam["height"]) == (1600, 1200)
    assert cam["params"].dtype == np.float64 and cam["params"].tolist() == [1469.2, 800, 600, -0.03]
    assert parse_image_list(path, with_intrinsics=False) == ["query/a.jpg", "b.jpg"]
    bad = tmp_path / "bad.txt"
    bad.write_text("a.jpg PINHOLE w 480 1 2 3 4\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        parse_image_list(bad)
    (tmp_path / "e.txt").write_text("")
    with pytest.raises(ValueError, match="no images"):
        parse_image_list(tmp_path / "e.txt")


def test_parse_image_lists_glob_of_day_and_night(tmp_path):
    (tmp_path / "day_time_queries_with_intrinsics.txt").write_text("query/day/a.jpg PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "night_time_queries_with_intrinsics.txt").write_text(
        "query/night/b.jpg PINHOLE 64 48 50 50 32 24\nquery/night/c.jpg PINHOLE 64 48 50 50 32 24\n")
    both = parse_image_lists(tmp_path / "*_time_queries_with_intrinsics.txt")
    assert [n for n, _ in both] == ["query/day/a.jpg", "query/night/b.jpg", "query/night/c.jpg"]
    one = parse_image_lists(tmp_path / "day_time_queries_with_intrinsics.txt")
    assert [n for n, _ in one] == ["query/day/a.jpg"]
    with pytest.raises(FileNotFoundError, match="No image list matches"):
        parse_image_lists(tmp_path / "*_nothing.txt")
    (tmp_path / "x_time_queries_with_intrinsics.txt").write_text("query/day/a.jpg PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(ValueError, match="query/day/a.jpg is listed in both"):
        parse_image_lists(tmp_path / "*_time_queries_with_intrinsics.txt")


def test_one_spelling_per_image_name(tmp_path):
    """#24 item 4: ``./0390.jpg`` and ``0390.jpg`` wrote one h5 group for two logged images."""
    path = tmp_path / "pairs.txt"
    path.write_text("./0390.jpg db//1.jpg\n0390.jpg db/1.jpg\nq/./a.jpg db/x/../2.jpg\n")
    assert parse_pairs(path) == [("0390.jpg", "db/1.jpg"), ("q/a.jpg", "db/2.jpg")]
    assert parse_retrieval(path) == {"0390.jpg": ["db/1.jpg"], "q/a.jpg": ["db/2.jpg"]}
    lst = tmp_path / "list.txt"
    lst.write_text("./q/a.jpg SIMPLE_RADIAL 10 10 5 5 5 0\n")
    assert parse_image_list(lst)[0][0] == "q/a.jpg"
    for bad in ("../outside.jpg a.jpg", "a.jpg /etc/passwd", "x/../../y.jpg a.jpg"):
        path.write_text("a.jpg b.jpg\n" + bad + "\n")
        with pytest.raises(ValueError, match=r"pairs.txt:2: image name .* is not a path inside"):
            parse_pairs(path)


def test_a_fifo_is_refused_not_read(tmp_path):
    """#24 item 11: a FIFO as a pairs file hung forever."""
    import os

    fifo = tmp_path / "pairs.txt"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        parse_pairs(fifo)


def test_invisible_characters_in_names_are_shown_escaped():
    """#24 item 14: names with a byte-order mark or a zero-width space were printed raw."""
    from casp_hloc.utils.parsers import shown

    assert shown("db/a.jpg") == "db/a.jpg" and shown("café.jpg") == "café.jpg"
    assert shown("a\u200b.jpg") == "'a\\u200b.jpg'" and shown("\ufeffa.jpg") == "'\\ufeffa.jpg'"
