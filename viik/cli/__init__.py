"""The ``viik`` command line: scenes, data, train, evaluate, export, serve."""

from __future__ import annotations

from viik.cli.parser import build_parser

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except OSError as exc:
        # A path given that cannot be read or written (an --out in a folder that does not exist
        # or may not be written): one line that names it, not a traceback.
        where = f": {exc.filename}" if exc.filename else ""
        raise SystemExit(f"error: {exc.strerror or exc}{where}") from None

