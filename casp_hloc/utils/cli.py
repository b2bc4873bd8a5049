"""Command-line plumbing shared by every ``python -m casp_hloc.<module>`` entry point.

* :func:`parse_args`: ``key.sub=value`` overrides (a positional ``overrides`` argument) may stand
  anywhere on the command line, before, between or after the flags; ``--verbose`` is accepted by
  every command.
* :class:`DeprecatedAliases`: a flag's first option string is its name, the others are old
  spellings still accepted with a deprecation warning.
* :func:`add_image_dir`: the image-root flag every step spells the same (``--image_dir``).
* :func:`print_main`: a CLI that runs ``main`` with the parsed flags and prints its output path;
  :func:`run_cli`: one that also resolves ``--conf`` with the trailing overrides and reports.
* :func:`run`: an error ends the command with one line ``error: <message>`` on stderr and exit
  status 1 (the traceback too with ``--verbose``); SIGTERM ends it like Ctrl-C, so that ``finally``
  blocks run (locks are released, worker processes are stopped).
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Sequence

from ..conf import parse_overrides
from . import io

VERBOSE = "--verbose"
logger = logging.getLogger("casp_hloc")


class DeprecatedAliases(argparse.Action):
    """Store the value; warn when the flag was given by one of its old spellings (every option
    string after the first), e.g. ``add_argument("--image_dir", "--images",
    action=DeprecatedAliases)``."""

    def __call__(self, parser, namespace, values, option_string=None):
        if option_string is not None and option_string != self.option_strings[0]:
            logger.warning("%s is deprecated; use %s", option_string, self.option_strings[0])
        setattr(namespace, self.dest, values)


def add_image_dir(parser: argparse.ArgumentParser, help: str, required: bool = True) -> None:
    """``--image_dir`` (hloc's name for the image root), ``--images`` kept as a deprecated alias."""
    parser.add_argument("--image_dir", "--images", type=Path, required=required,
                        action=DeprecatedAliases, help=f"{help} (--images: deprecated)")


def print_main(build_parser: Callable[[], argparse.ArgumentParser], main: Callable[..., Any],
               argv: Sequence[str] | None = None) -> Any:
    """``main(**flags)``; its result (an output path) is printed and returned."""
    out = main(**vars(parse_args(build_parser(), argv)))
    print(out)
    return out


def run_cli(parser: argparse.ArgumentParser, main: Callable[..., Any],
            resolve_conf: Callable[[dict, dict], None], report: Callable[[Any, dict], None],
            argv: Sequence[str] | None = None) -> Any:
    """Parse ``argv``; ``resolve_conf(args, overrides)`` sets ``args["conf"]`` from the flags and
    the trailing ``key.sub=value`` overrides; run ``main(**args)``, ``report(result, args)`` and
    return the result."""
    args = vars(parse_args(parser, argv))
    resolve_conf(args, parse_overrides(args.pop("overrides")))
    out = main(**args)
    report(out, args)
    return out


_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*=")


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None
               ) -> argparse.Namespace:
    """``parser.parse_args`` where ``key.sub=value`` overrides may stand anywhere (when the parser
    has a positional ``overrides``), also right after a flag taking several values, and where
    ``--verbose`` is accepted (kept in the namespace only when the parser defines it itself)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    actions = parser._option_string_actions  # noqa: SLF001 - argparse has no public accessor
    if VERBOSE not in actions:
        argv = [a for a in argv if a != VERBOSE]
    has_overrides = any(a.dest == "overrides" and not a.option_strings for a in parser._actions)
    if not has_overrides:
        return parser.parse_args(argv)
    rest, overrides = [], []
    takes_value = False
    for token in argv:
        if takes_value:  # the value of a single-value flag, whatever it looks like
            rest.append(token)
            takes_value = False
        elif token.startswith("-"):
            rest.append(token)
            action = actions.get(token)
            takes_value = action is not None and action.nargs in (None, 1)
        elif _OVERRIDE.match(token):
            overrides.append(token)
        else:
            rest.append(token)
    args = parser.parse_args(rest)
    args.overrides = overrides + list(args.overrides or [])
    return args


def _message(err: BaseException) -> str:
    if isinstance(err, KeyError) and len(err.args) == 1:
        text = str(err.args[0])
    else:
        text = str(err)
    text = text.strip() or type(err).__name__
    return text


class _Terminated(KeyboardInterrupt):
    pass


def _on_sigterm(signum, frame):
    raise _Terminated()


def run(cli: Callable[[Sequence[str]], Any], argv: Sequence[str] | None = None) -> Any:
    """Run ``cli(argv)`` as a program: one clear error line instead of a traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = VERBOSE in argv
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        pass
    try:
        return cli(argv)
    except _Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        sys.exit(128 + signal.SIGTERM)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as err:  # noqa: BLE001 - the point of this function
        if verbose:
            traceback.print_exc()
        print(f"error: {_message(err)}", file=sys.stderr)
        if io.is_disk_full(err):
            # HDF5 keeps a file whose write failed for lack of space half-closed and crashes
            # on it when the interpreter shuts down (h5py issue 914, a bug in libhdf5): the
            # error is printed, every file of ours is closed or removed, so leave at once
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(1)
        sys.exit(1)

