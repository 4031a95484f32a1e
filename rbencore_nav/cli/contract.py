"""The exit-code contract shared by every ``rbencore-nav`` command, and the error reporting behind it.

====  =========================================================================================
code  meaning
====  =========================================================================================
0     success
1     the command ran but its result failed a threshold (``--max-invalid-frac``, too many skipped
      or failed records, a degenerate scaling fit)
2     bad input or usage: unreadable / malformed file (the message names the file, line or sample
      and field), invalid option, unusable output path, missing optional extra
3     internal error (a bug): one line ``rbencore-nav CMD: internal error: TYPE: MESSAGE``
130   interrupted (Ctrl-C)
====  =========================================================================================

Without ``-v`` no traceback is printed; ``-v`` (anywhere on the command line) adds it.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import traceback
from collections.abc import Callable

from rbencore_nav.core.redact import redact

EXIT_OK, EXIT_THRESHOLD, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

EXIT_CODES_HELP = """exit codes:
  0  success
  1  the command ran but the result failed a threshold (--max-invalid-frac, too many skipped or
     failed records, a degenerate scaling fit)
  2  bad input or usage (the message names the file / line / sample and field), an unusable output
     path, or a missing optional extra (the message says which to install)
  3  internal error: a one-line message; run with -v (accepted anywhere) for the traceback"""

EXTRAS: dict[str, str] = {
    "torch": "engine", "transformers": "engine", "peft": "engine", "accelerate": "engine", "tokenizers": "engine",
    "safetensors": "engine", "trl": "engine", "gymnasium": "sim", "highway_env": "sim", "pygame": "sim",
    "nuscenes": "nuscenes", "pyquaternion": "nuscenes", "pandas": "pandas", "datasets": "dev", "httpx2": "vqa",
}
REQUIRES: dict[str, tuple[str, ...]] = {"convert highway": ("gymnasium", "highway_env"),
                                        "sim": ("gymnasium", "highway_env")}


def unit_fraction(text: str) -> float:
    """argparse ``type`` for a fraction in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def bounded_int(minimum: int) -> Callable[[str], int]:
    """argparse ``type`` for an integer >= ``minimum`` (a float, a boolean word or a smaller value is refused)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value

    parse.__name__ = f"int>={minimum}"
    return parse


def _float_above(text: str, minimum: float, inclusive: bool) -> float:
    """``text`` as a finite float > ``minimum`` (>= when ``inclusive``), else ``ArgumentTypeError``."""
    bar = f"{'>=' if inclusive else '>'} {minimum:g}"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number {bar}, got {text!r}") from None
    if not ((value >= minimum if inclusive else value > minimum) and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number {bar}, got {text}")
    return value


def positive_float(text: str) -> float:
    """argparse ``type`` for a finite number > 0."""
    return _float_above(text, 0.0, inclusive=False)


def nonneg_float(text: str) -> float:
    """argparse ``type`` for a finite number >= 0."""
    return _float_above(text, 0.0, inclusive=True)


def missing_extra(exc: ImportError) -> str | None:
    """``pip install`` hint for an import error of an optional dependency (None for anything else)."""
    name = (exc.name or "").split(".")[0]
    if not name and str(exc).startswith("No module named "):
        name = str(exc).split("'")[1].split(".")[0] if "'" in str(exc) else ""
    extra = EXTRAS.get(name)
    if extra is None:
        return None
    return f"missing optional dependency {name!r}; install it with: pip install \"rbencore-nav[{extra}]\""


def check_requirements(command: str) -> None:
    """Raise ``ModuleNotFoundError`` before any work when ``command`` needs a module that is not installed.

    This catches the missing extra in the main process, before worker processes are spawned.
    """
    for name in REQUIRES.get(command, ()):
        if importlib.util.find_spec(name) is None:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


def one_line(text: str) -> str:
    """``text`` with its lines joined by spaces (messages must fit one line)."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _message(exc: BaseException) -> str:
    if isinstance(exc, KeyError) and exc.args:
        return one_line(str(exc.args[0]))
    return one_line(str(exc)) or type(exc).__name__


def _is_input_error(exc: BaseException) -> bool:
    if isinstance(exc, (ValueError, KeyError, OSError)):
        return True
    return any(c.__module__.startswith("yaml") and c.__name__ == "YAMLError" for c in type(exc).__mro__)


def classify(exc: BaseException) -> tuple[int, str]:
    """``(exit code, one-line message)`` for an exception that ended a command."""
    if isinstance(exc, ImportError):
        hint = missing_extra(exc)
        if hint is not None:
            return EXIT_INPUT, hint
        if not isinstance(exc, ModuleNotFoundError):  # raised on purpose with an explanation (e.g. load_devkit)
            return EXIT_INPUT, _message(exc)
    if isinstance(exc, SystemExit) and isinstance(exc.code, str):
        return EXIT_INPUT, one_line(exc.code)
    if _is_input_error(exc):
        return EXIT_INPUT, _message(exc)
    return EXIT_INTERNAL, f"internal error: {type(exc).__name__}: {_message(exc)}"


def silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot raise BrokenPipeError again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # not a real file descriptor (e.g. captured in tests)
        return


def run_command(fn: Callable[[], int], command: str, verbose: int) -> int:
    """Run ``fn`` under the contract: every exception becomes an exit code and one line on stderr."""
    try:
        return int(fn() or 0)
    except BrokenPipeError:  # the reader went away (`... | head`): not an error of ours
        silence_stdout()
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"rbencore-nav {command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        return _report(exc, command, verbose)
    except Exception as exc:  # noqa: BLE001 - the outermost boundary: classify, report on one line
        return _report(exc, command, verbose)


def _report(exc: BaseException, command: str, verbose: int) -> int:
    code, message = classify(exc)
    message = redact(message)
    if verbose:
        print(redact("".join(traceback.format_exception(type(exc), exc, exc.__traceback__))), end="",
              file=sys.stderr)
    if code == EXIT_INTERNAL:
        line = f"rbencore-nav {command}: {message}" + ("" if verbose else " (-v for the traceback)")
    else:
        line = f"rbencore-nav {command}: error: {message}"
    print(line, file=sys.stderr)
    return code
