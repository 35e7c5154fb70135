"""The one place command lines turn bad input into one line `error: …` and exit code 2: usage errors,
library errors (SynthtrajError, the predictor's included) and I/O errors. Both CLIs (synthtraj, predictor)
use it."""

from __future__ import annotations

import sys

import click

from synthtraj.errors import SynthtrajError, os_error_message


class CliError(click.ClickException):
    """A one-line user error, exit code 2 (like click's own usage errors)."""

    exit_code = 2

    def show(self, file=None) -> None:
        """The error line on stderr; on stdout when stderr cannot be written (a full disk, a closed pipe)."""
        try:
            click.echo(f"error: {self.format_message()}", file=file or sys.stderr)
        except (OSError, ValueError):
            click.echo(f"error: {self.format_message()}")


class OneLineErrors:
    """Mixin for click commands and groups: usage errors, library errors and I/O errors (permission, disk
    full, file too large, is a directory: `error: PATH: reason`) end as one line `error: …`, exit 2. The
    library's writers remove their temp files before the error gets here."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as e:
            raise CliError(usage_message(e)) from None

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except SynthtrajError as e:
            raise CliError(str(e)) from None
        except click.UsageError as e:
            raise CliError(usage_message(e)) from None
        except OSError as e:
            raise CliError(os_error_message(e)) from None


def usage_message(e: click.UsageError) -> str:
    """click's message; a bad value as `--flag: message` (the flag as written in --help)."""
    bad_value = isinstance(e, click.BadParameter) and not isinstance(e, click.MissingParameter)
    if bad_value and e.param is not None and e.param_hint is None:
        p = e.param
        name = "/".join(p.opts) if isinstance(p, click.Option) else p.human_readable_name
        return f"{name}: {e.message}"
    return e.format_message()


class Command(OneLineErrors, click.Command):
    """A click command whose usage errors and library errors end as `error: …`, exit 2, no traceback."""


class Group(OneLineErrors, click.Group):
    """A click group whose every subcommand's bad input ends as one line, exit 2."""
