"""User-facing errors: one line, exit status 2, no traceback."""
from __future__ import annotations

import argparse
import functools
import sys


class UserError(Exception):
    """Bad input from the user (a file, a field, a flag). Its message is one line
    that names the problem and, where there is one, the fix; several independent
    problems found at once (the missing items of a plant) are one line each. ``code``: the
    exit status (2)."""

    code = 2


class Interrupted(UserError):
    """Ctrl-C, with what was kept and how to go on: one line, exit status 130."""

    code = 130


def exits_cleanly(main):
    """Decorate a CLI entry point so a UserError prints one line and exits 2 (its ``code``), and
    Ctrl-C prints one line and exits 130."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except UserError as err:
            for line in str(err).splitlines():
                print(f"error: {line}", file=sys.stderr)
            sys.exit(err.code)
        except KeyboardInterrupt:
            print("error: interrupted (Ctrl-C)", file=sys.stderr)
            sys.exit(130)

    return wrapper


class ArgumentParser(argparse.ArgumentParser):
    """argparse with its errors as a UserError: one ``error:`` line naming the flag and pointing
    at --help, exit status 2 (argparse itself prints the whole usage first)."""

    def error(self, message):
        raise UserError(f"{self.prog}: {message}; see {self.prog} --help")
