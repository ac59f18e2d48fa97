"""The `python -m cascade_torch.export` command line."""

import sys
from pathlib import Path
from typing import Optional, Sequence

from ..runtime.export import export
from .args import as_bool, error_line, expected_errors, parse_overrides

SPEC = {
    "checkpoint": (Path, ...),
    "out": (Path, ...),
    "format": (str, "torchscript"),
    "check": (as_bool, True),
    "tol": (float, 1e-5),
    "freeze": (as_bool, True),
    "small_batch": (int, 8),
    "fuse": (as_bool, True),
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse_overrides(argv, SPEC, "cascade_torch.export")
        export(args["checkpoint"], args["out"], fmt=args["format"], check=args["check"], tol=args["tol"],
               freeze=args["freeze"], small_batch=args["small_batch"], fuse=args["fuse"])
    except expected_errors() as e:  # bad file, truncated, empty, damaged: one line, no traceback
        print(error_line(e), file=sys.stderr)
        return 2
    return 0
