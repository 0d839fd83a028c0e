"""Helpers every command-line tool uses: versions for the record, the run wrapper, progress, JSON, figures."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..compilation import use_compilation_cache
from ..files import save_figure as save_figure
from ..versions import versions as versions


def run_cli(prog: str, parser, run, argv: list[str] | None, show: str | None = None,
            cache: Callable[[argparse.Namespace], bool] | None = None) -> int:
    """Parse ``argv``, turn on float64, call ``run(args)``; a ``ValueError`` exits 2, Ctrl-C 130.

    ``show`` names a file under ``args.out`` to print after a successful run. The
    persistent compilation cache is on unless ``cache(args)`` says otherwise.
    """
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache is None or cache(args):
        use_compilation_cache()
    try:
        if getattr(args, "cpu_devices", None) is not None:
            from fjsac_jax.devices import use_cpu_cores

            use_cpu_cores(args.cpu_devices or None)
        run(args)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    if show:
        print((Path(args.out) / show).read_text())
    return 0


def log(message: str) -> None:
    """Progress line on stderr with a wall-clock stamp."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def jsonable(value: Any) -> Any:
    """Recursively turn arrays and NumPy scalars into JSON-ready Python values."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray | np.generic) or hasattr(value, "__array__"):
        return np.asarray(value).tolist()
    return value


def command_parser(prog: str, description: str, out: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of a tool: its name, what it does and, with ``out``, ``--out`` (the results folder)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    if out is not None:
        parser.add_argument("--out", default=out, help=f"output folder (default {out})")
    return parser


def help_text(docstring: str | None) -> str:
    """A command module's docstring as its ``--help`` description: what follows the title line."""
    body = (docstring or "").partition("\n")[2].strip()
    return " ".join(body.split("\n\n")[0].split())
