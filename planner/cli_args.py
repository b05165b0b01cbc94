"""What every `cropnav` command shares on its command line (the one home for it).

The rule (README, "Errors and exit codes"): a command given bad arguments
prints one line on stderr naming the bad value and what is allowed, and exits
2; a command that fails while running prints one line ``PROG: error: ...``
and exits 1; neither shows a traceback unless ``--debug`` (any command, or
``cropnav --debug COMMAND``) or ``CROPNAV_DEBUG=1`` asks for one.

- :class:`ArgumentParser`: argparse with a one-line ``error()`` (exit 2), help
  that shows each option's default (also for options without a help text),
  and a ``--debug`` option.
- type functions for ``add_argument(type=...)``: :func:`positive_int`,
  :func:`nonnegative_int`, :func:`finite_float`, :func:`positive_float`,
  :func:`nonnegative_float`, :func:`probability`, :func:`port`, :func:`any_port`,
  :func:`endpoint`; :func:`int_at_least` and :func:`float_range` build others.
- :func:`key_values`: ``KEY=VALUE`` words (``--set``, ``--augment``,
  ``--max-samples``, ``--course-set``) to a dict, the value read as JSON.
- :func:`usage_error` for checks after parsing (prints the line, returns 2);
  :func:`model_file_problem` says why a file given as a model is not one.
- :func:`run_main`: calls a command's ``main(argv)`` and turns an uncaught
  exception into the one line and exit 1 (``dashboard/cli.py`` wraps every
  command with it; modules use it under ``if __name__ == "__main__"``).

Standard library only: importing it costs nothing (``model_file_problem``
imports torch when it is called).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Collection, Sequence
from typing import Any

__all__ = [
    "ArgumentParser",
    "debug_enabled",
    "set_debug",
    "usage_error",
    "run_main",
    "one_line",
    "positive_int",
    "nonnegative_int",
    "int_at_least",
    "finite_float",
    "positive_float",
    "nonnegative_float",
    "float_range",
    "probability",
    "port",
    "any_port",
    "endpoint",
    "ENDPOINT_EXAMPLE",
    "model_file_problem",
    "key_values",
]

DEBUG_ENV = "CROPNAV_DEBUG"
ENDPOINT_EXAMPLE = "tcp/127.0.0.1:7448"
_debug = False


# --- debug -----------------------------------------------------------------------------------


def set_debug(on: bool = True) -> None:
    """Show tracebacks (here and in the child processes this one starts)."""
    global _debug
    _debug = bool(on)
    if on:
        os.environ[DEBUG_ENV] = "1"


def debug_enabled() -> bool:
    return _debug or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


class _DebugAction(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        set_debug(True)


# --- the parser ----------------------------------------------------------------------------


def _with_default(action: argparse.Action) -> str | None:
    """``action``'s help with ``(default: X)`` after it, unless the help already says its
    default, is suppressed, or there is no default to show (None, False, empty)."""
    text = action.help or ""
    default = action.default
    if (
        text == argparse.SUPPRESS
        or default is None
        or default is False
        or default is argparse.SUPPRESS
        or default == []
        or "default" in text.lower()
        or (not action.option_strings and action.nargs not in ("?", "*"))
    ):
        return action.help
    shown = " ".join(str(v) for v in default) if isinstance(default, (list, tuple)) else str(default)
    return f"{text} (default: {(shown or repr(shown)).replace('%', '%%')})".strip()


class ArgumentParser(argparse.ArgumentParser):
    """argparse, with a bad argument reported in ONE line ``PROG: error: ...`` (exit 2),
    defaults in the help, and ``--debug``. Subparsers are of the same class."""

    def __init__(self, *args, debug_option: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        if debug_option and self.add_help:
            self.add_argument(
                "--debug", action=_DebugAction, help="on an error, show the Python traceback (also: CROPNAV_DEBUG=1)"
            )

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        action.help = _with_default(action)  # every option's help shows its default
        return action

    def add_subparsers(self, **kwargs):
        kwargs.setdefault("parser_class", type(self))
        return super().add_subparsers(**kwargs)

    def error(self, message: str):  # noqa: D401 - argparse's hook
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def usage_error(prog: str, message: str) -> int:
    """A bad value found after parsing: one line on stderr; returns the exit status 2."""
    print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
    return 2


def key_values(
    items: Sequence[str], *, keys: Collection[str] | None = None, expect: str = "KEY=VALUE", strict: bool = False
) -> dict[str, Any]:
    """``KEY=VALUE`` words -> {KEY: VALUE}, VALUE read as JSON (``168``, ``[18, 36]``, ``true``) and, unless
    ``strict``, kept as text when it is not JSON (``backbone=mobilenet``). ValueError naming the word when it
    has no ``=``, no key or a key not in ``keys`` (``expect`` says what was expected), or a value that is
    not JSON when ``strict``. The caller checks the values' types and ranges."""
    out: dict[str, Any] = {}
    for it in items:
        key, eq, raw = it.partition("=")
        if not eq or not key or (keys is not None and key not in keys):
            raise ValueError(f"{it!r} is not {expect}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            if strict:
                raise ValueError(f"{it!r}: {raw!r} is not a number, a JSON list or true/false") from None
            out[key] = raw
    return out


def model_file_problem(path) -> str | None:
    """Why ``path`` is no model file :func:`planner.models.load_model` can load; None when it is one.
    (Loads it: imports torch.)"""
    from pathlib import Path

    if not Path(path).is_file():
        return f"no such model file: {path}"
    from .models import load_model

    try:
        load_model(path)
    except Exception as exc:  # noqa: BLE001 - any failure to load is the file's
        return f"{path} is not a cropnav model file ({one_line(exc)})"
    return None


# --- running a command ----------------------------------------------------------------------

# exception types whose message says it all; others are named, e.g. "UnpicklingError: ..."
_PLAIN = (ValueError, RuntimeError, OSError)
_LONG = 160  # characters of an exception's message kept in the one line


def one_line(exc: BaseException) -> str:
    """An exception as one line: its message's first line, named by its type where that helps."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    if len(lines) > 1 and text.endswith(":"):  # "failed:\n<details>\n...\nKeyError: 'x'": the last line says why
        text += " ... " + lines[-1]
    if len(text) > _LONG:  # e.g. torch's weights-only explanation: its first sentence
        cut = text.find(". ", 0, _LONG)
        text = text[: cut + 1] if cut > 0 else text[:_LONG] + "..."
    if not text:
        return type(exc).__name__
    if type(exc) in _PLAIN or (isinstance(exc, OSError) and text.startswith("[Errno")):
        return text
    return f"{type(exc).__name__}: {text}"


def run_main(
    main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None, *, prog: str
) -> int:
    """``main(argv)``, with an uncaught exception turned into one line on stderr and exit 1
    (exit 130 on Ctrl-C); with ``--debug`` / ``CROPNAV_DEBUG=1`` the exception propagates."""
    try:
        return int(main(argv) or 0)
    except KeyboardInterrupt:
        if debug_enabled():
            raise
        print(f"\n{prog}: interrupted", file=sys.stderr, flush=True)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place that turns any failure into one line
        if debug_enabled():
            raise
        sys.stdout.flush()
        print(f"{prog}: error: {one_line(exc)} (--debug shows the traceback)", file=sys.stderr, flush=True)
        return 1


# --- argument types ---------------------------------------------------------------------------


def int_at_least(low: int, *, what: str | None = None) -> Callable[[str], int]:
    """A type: a whole number >= ``low``."""
    what = what or f"a whole number >= {low}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return value

    return parse


positive_int = int_at_least(1, what="a whole number >= 1")
nonnegative_int = int_at_least(0, what="a whole number >= 0")


def _float(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    return value


def float_range(
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    unit: str = "",
) -> Callable[[str], float]:
    """A type: a finite number within [low, high] (``low_open``/``high_open``: excluded)."""
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high:g}")
    what = "a finite number" + (" " + " and ".join(parts) if parts else "") + (f" ({unit})" if unit else "")

    def parse(text: str) -> float:
        value = _float(text)
        ok = math.isfinite(value)
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value < high if high_open else value <= high
        if not ok:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return value

    return parse


finite_float = float_range()
positive_float = float_range(0.0, low_open=True)
nonnegative_float = float_range(0.0)
probability = float_range(0.0, 1.0)


def port(text: str) -> int:
    """A TCP port to serve on, 1-65535."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = -1
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port (1-65535)")
    return value


def any_port(text: str) -> int:
    """A TCP port, or 0 for any free one: 0-65535."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port (1-65535, or 0 for any free port)")
    return value


_ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def endpoint(text: str) -> str:
    """A Zenoh endpoint, ``PROTOCOL/ADDRESS`` (e.g. tcp/127.0.0.1:7448; tcp, udp, tls, quic and
    ws need HOST:PORT)."""
    bad = argparse.ArgumentTypeError(f"{text!r} is not a Zenoh endpoint (PROTOCOL/HOST:PORT, e.g. {ENDPOINT_EXAMPLE})")
    proto, sep, address = str(text).partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in _ENDPOINT_PROTOCOLS or not address:
        raise bad
    if proto in _HOST_PORT:
        host, colon, number = address.rpartition(":")
        if not colon or not host or host in ("[]",):
            raise bad
        try:
            any_port(number)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a Zenoh endpoint: port {number!r} is not 0-65535"
            ) from None
    return str(text)


for _name in ("positive_int", "nonnegative_int", "finite_float", "positive_float", "nonnegative_float", "probability"):
    globals()[_name].__name__ = _name  # argparse names a type function in some of its messages
del _name
