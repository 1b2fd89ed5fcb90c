"""The ``hsvjax`` command line: ``hsvjax tune | sweep | trim | linearize | zeros | report``.

This package imports neither JAX nor hsvjax until a command runs, so ``hsvjax --help`` and every
``hsvjax COMMAND --help`` answer at once (``hsvjax/__init__.py`` imports JAX: the console script
enters here, outside that package). ``python -m hsvjax`` runs the same commands after importing
the package. See docs/cli.md.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from . import linearize, report, sweep, trim, tune
from ._args import HelpFormatter

__all__ = ["COMMANDS", "build_parser", "main"]

#: command name -> module with HELP, DESCRIPTION, add_arguments(p), check(p, args), run(p, args)
COMMANDS: dict[str, Any] = {
    "tune": tune,
    "sweep": sweep,
    "trim": trim,
    "linearize": linearize.LINEARIZE,
    "zeros": linearize.ZEROS,
    "report": report,
}


def _version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("hsvjax")
    except importlib.metadata.PackageNotFoundError:  # a source tree that is not installed
        return "0+unknown"


def build_parser(prog: str = "hsvjax") -> argparse.ArgumentParser:
    """The top-level parser with one subparser per command (no heavy import)."""
    p = argparse.ArgumentParser(
        prog=prog,
        description="hsvjax: a differentiable JAX simulator of a flexible air-breathing hypersonic "
        "vehicle. Units: ft, ft/s, psf, slug; angles in degrees on the command line.",
        epilog="'hsvjax COMMAND --help' for a command's flags.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in COMMANDS.items():
        s = sub.add_parser(
            name, help=cmd.HELP, description=cmd.DESCRIPTION, formatter_class=HelpFormatter
        )
        cmd.add_arguments(s)
        s.set_defaults(_command=cmd, _parser=s)
    return p


def main(argv=None, prog: str = "hsvjax") -> int:
    """Parse and check ``argv`` (default ``sys.argv[1:]``), then run the command; returns its
    exit status. A bad flag is argparse's one-line error with exit status 2, before anything is
    written."""
    args = build_parser(prog).parse_args(argv)
    cmd, sp = args._command, args._parser
    del args._command, args._parser
    cmd.check(sp, args)
    return cmd.run(sp, args)


def console() -> None:
    """The ``hsvjax`` console script."""
    sys.exit(main())
