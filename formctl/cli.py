"""The ``formctl`` command line: one entry point, subcommands with shared flag names.

Exit codes: 0 success, 2 bad input (one line naming the problem, no traceback), 1 any
other failure.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from formctl.errors import CheckpointError, ConfigError, FormctlError, SolverNotFoundError

__all__ = ["main", "SUBCOMMANDS"]

#: Modules that provide subcommands (``add_parser`` + ``main``); missing ones are skipped, so a
#: subcommand appears as soon as its module exists.
SUBCOMMANDS = (
    "formctl.commands.run",
    "formctl.commands.demo",
    "formctl.commands.plot",
    "formctl.commands.compare",
    "formctl.commands.train",
    "formctl.commands.eval",
    "formctl.commands.ablate",
    "formctl.commands.reproduce",
    "formctl.commands.export",
    "formctl.commands.sweep",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"formctl: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand."""
    parser = _Parser(prog="formctl", description="Rigid multi-formation control of wheeled mobile robots.")
    from formctl import __version__

    parser.add_argument("--version", action="version", version=f"formctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.add_parser(sub)
    for p in sub.choices.values():  # every flag's help ends with its default
        p.formatter_class = argparse.ArgumentDefaultsHelpFormatter
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    # Loading the subcommands imports numpy, numba, scipy...: a KeyboardInterrupt raised inside a
    # C extension's import can surface as an ImportError with a page of advice, so Ctrl-C here
    # ends the process at once, quietly, with 130.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, _interrupted_while_loading) if main_thread else None
    try:
        parser = build_parser()
    except KeyboardInterrupt:
        print("formctl: interrupted", file=sys.stderr)
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    args = parser.parse_args(argv)
    interrupted: list[int] = []

    def on_interrupt(signum: int, frame: object) -> None:  # remembered, then raised as usual
        interrupted.append(signum)
        raise KeyboardInterrupt

    def unraisable(info: Any) -> None:  # e.g. raised inside a ctypes callback of numba's compiler
        if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
            threading.Timer(0.05, signal.raise_signal, (signal.SIGINT,)).start()  # again, once out of the callback
            return
        previous_hook(info)

    previous_hook = sys.unraisablehook
    if main_thread:
        signal.signal(signal.SIGINT, on_interrupt)
        sys.unraisablehook = unraisable
    try:
        from formctl.commands.common import check_common_args

        check_common_args(args)
        code = int(args.func(args) or 0)
        if interrupted:  # a library swallowed the KeyboardInterrupt (numba's compiler can): still report it
            print("formctl: interrupted; finished results are saved, run again to resume", file=sys.stderr)
            return 130
        return code
    except (ConfigError, CheckpointError, SolverNotFoundError, FileNotFoundError) as exc:
        print(f"formctl: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except RecursionError:
        print("formctl: error: input nested too deeply", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formctl: interrupted; finished results are saved, run again to resume", file=sys.stderr)
        return 130
    except FormctlError as exc:
        print(f"formctl: error: {one_line(exc)}", file=sys.stderr)
        return 1
    except Exception:
        if interrupted:  # the swallowed interrupt broke the library on its way out (numba's cache:
            # "no compiled object yet"): an interrupt all the same, not an error
            print("formctl: interrupted; finished results are saved, run again to resume", file=sys.stderr)
            return 130
        raise
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
            sys.unraisablehook = previous_hook


def _interrupted_while_loading(signum: int, frame: object) -> None:
    os.write(2, b"formctl: interrupted\n")
    os._exit(130)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line."""
    return " ".join(str(exc).split("\n")).strip() or type(exc).__name__


def run() -> None:
    """Console entry point: `main`, then exit with its code.

    After an interrupt (code 130) the process ends with ``os._exit``, skipping the interpreter's
    teardown: a Ctrl-C that lands inside numba's LLVM compiler can leave it in a state whose
    teardown crashes (seen once: SIGSEGV right after the "interrupted" line). Every result is
    written atomically and every file is closed by then, so nothing is lost by skipping it.
    """
    try:
        code = main()
    except KeyboardInterrupt:  # between the imports and main's own handler
        code = 130
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    run()
