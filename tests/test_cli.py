"""utils.cli: flag aliases, overrides anywhere, one-line errors."""
import logging
from pathlib import Path

import pytest

from casp_hloc import match_pairs
from casp_hloc.utils import cli


def test_image_dir_flag_and_its_deprecated_alias(caplog):
    parser = match_pairs.build_parser()
    with caplog.at_level(logging.WARNING, logger="casp_hloc"):
        args = cli.parse_args(parser, ["--image_dir", "imgs", "--pairs", "p.txt"])
    assert args.image_dir == Path("imgs") and not caplog.records
    with caplog.at_level(logging.WARNING, logger="casp_hloc"):
        args = cli.parse_args(parser, ["--images", "old", "--pairs", "p.txt", "batch_size=2"])
    assert args.image_dir == Path("old") and args.overrides == ["batch_size=2"]
    assert [r.getMessage() for r in caplog.records] == ["--images is deprecated; use --image_dir"]
    with pytest.raises(SystemExit):  # still required under either spelling
        cli.parse_args(parser, ["--pairs", "p.txt"])


def test_run_prints_one_error_line(capsys):
    def failing(argv):
        raise ValueError("pairs.txt:3: bad line")

    with pytest.raises(SystemExit) as exit_info:
        cli.run(failing, [])
    assert exit_info.value.code == 1
    assert capsys.readouterr().err == "error: pairs.txt:3: bad line\n"
