"""``exoassist`` command line: one sub-command per module of this package.

Each sub-command module defines ``register(subparsers) -> None``, which adds its parser
and sets ``func`` (a callable taking the parsed ``argparse.Namespace`` and returning an
exit code).  Errors print one line to stderr naming the bad argument and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from .. import __version__


class CliError(Exception):
    """A user error: printed as one line on stderr, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exoassist",
        description="Assistive NMPC force control of a series-elastic exoskeleton (FUM-Physio + FUM-LSEA).",
    )
    parser.add_argument("--version", action="version", version=f"exoassist {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from .. import cli

    for mod in sorted(pkgutil.iter_modules(cli.__path__), key=lambda m: m.name):
        if mod.name in ("main", "common") or mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"{cli.__name__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except CliError as exc:
        print(f"exoassist {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
