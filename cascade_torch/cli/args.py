"""One argument layer for the command lines: `key=value` parsing (export, infer, bench) and
the one way every command turns an expected failure into an `error:` line and exit 2."""

import logging
import sys
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple


class CliError(ValueError):
    """A bad `key=value` command-line argument; the message names the key and what was expected."""


def parse_overrides(argv: Sequence[str], spec: Mapping[str, Tuple[Callable[[str], Any], Any]],
                    prog: str) -> Dict[str, Any]:
    """Parse Hydra-style `key=value` arguments against a spec.

    Args:
        argv: the arguments (without the program name).
        spec: key -> (converter, default); a default of `...` marks a required key.
        prog: program name for messages.

    Returns:
        dict of every key of `spec`, converted.

    Raises:
        CliError: unknown key, missing required key, malformed token or value.
    """
    out: Dict[str, Any] = {}
    for tok in argv:
        if tok in ("-h", "--help"):
            keys = " ".join(f"{k}=..." if d is ... else f"[{k}={d}]" for k, (_, d) in spec.items())
            raise CliError(f"usage: python -m {prog} {keys}")
        key, sep, val = tok.partition("=")
        key = key.lstrip("+")
        if not sep or not key:
            raise CliError(f"{prog}: expected key=value arguments, got {tok!r}")
        if key not in spec:
            raise CliError(f"{prog}: unknown key {key!r}; expected one of {sorted(spec)}")
        conv = spec[key][0]
        try:
            out[key] = conv(val)
        except (TypeError, ValueError) as e:
            raise CliError(f"{prog}: bad value {val!r} for {key}: {e}") from None
    for key, (conv, default) in spec.items():
        if key not in out:
            if default is ...:
                raise CliError(f"{prog}: missing required argument {key}=...")
            out[key] = default
    return out


def as_bool(v: str) -> bool:
    """'true'/'false' (also 1/0, yes/no) -> bool."""
    s = str(v).strip().lower()
    if s in ("true", "1", "yes", "on"):
        return True
    if s in ("false", "0", "no", "off"):
        return False
    raise ValueError("expected true or false")


def optional_str(v: str) -> Optional[str]:
    return None if v.strip().lower() in ("", "null", "none") else v


def expected_errors() -> Tuple[type, ...]:
    """The exception types that mean "bad input", not "bug": every command line turns them
    into one line on stderr and exit status 2 (anything else keeps its traceback).

    Imported here, lazily, so that `args` stays importable without the heavy modules.
    """
    from ..camera.depth_io import DepthFileError
    from ..camera.pinhole import CameraConfigError
    from ..config.validate import ConfigError
    from ..data.build import BuildClipError, BuildConfigError
    from ..data.dataset import DatasetError
    from ..io.checkpoint import CheckpointError
    from ..io.integrity import IntegrityError
    from ..mocap.errors import MocapParseError
    from ..runtime.export import ExportError
    from ..runtime.infer import InferError

    return (CliError, ConfigError, CheckpointError, IntegrityError, ExportError, InferError, DepthFileError,
            DatasetError, MocapParseError, BuildConfigError, BuildClipError, CameraConfigError, OSError)


def error_line(exc: BaseException) -> str:
    """One line for stderr: `error: <message>` with any line breaks of the message folded."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError) and exc.filename:
        text = f"{exc.filename}: {exc.strerror or text}"
    return f"error: {text}"


def run_job(job: Callable[[Any], Any], cfg: Any, log: logging.Logger) -> Any:
    """Run a Hydra command's job; an expected failure becomes one `error:` line on stderr and exit 2.

    Args:
        job: the command's function (`train`, `evaluate`), called with `cfg`.
        cfg: the composed config.
        log: the command's logger (the message also goes to the run's log file).
    """
    from ..config.constraints import ConfigError

    try:
        return job(cfg)
    except ConfigError as e:
        log.error("bad config: %s", e)
        print(f"error: bad config value: {e}", file=sys.stderr)
        sys.exit(2)
    except expected_errors() as e:  # a damaged or unreadable file met after the config checks
        log.error("%s", e)
        print(error_line(e), file=sys.stderr)
        sys.exit(2)
