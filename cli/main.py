"""The ``md`` click group: built-in verbs, then the verbs plugins add."""

from __future__ import annotations

import importlib
import re
import signal
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import click

from mdcore import __version__
from mdcore.errors import FieldError, MdError

#: modules whose ``command`` joins the group, in ``md --help`` order
COMMAND_MODULES: tuple[str, ...] = (
    "md_cli.commands.shapes",
    "md_cli.commands.fit",
    "md_cli.commands.train",
    "md_cli.commands.sample",
    "md_cli.commands.complete",
    "md_cli.commands.interpolate",
    "md_cli.commands.export",
    "md_cli.commands.extract",
    "md_cli.commands.eval",
    "md_cli.commands.render",
    "md_cli.commands.view",
    "md_cli.commands.bench",
    "md_cli.commands.plugins",
    "md_cli.commands.demo",
)


def out_of_memory(exc: BaseException) -> str | None:
    """One line for an allocation that failed (torch's CUDA OutOfMemoryError, its CPU
    allocator's RuntimeError, numpy's MemoryError), else None. By class name: torch need not
    be imported here."""
    text = str(exc)
    cpu = isinstance(exc, RuntimeError) and "can't allocate memory" in text
    if not (type(exc).__name__ == "OutOfMemoryError" or isinstance(exc, MemoryError) or cpu):
        return None
    where = "the GPU" if "CUDA" in text else "the CPU"
    asked = ""
    if found := re.search(r"allocate (\d+) bytes", text):
        asked = f" (an allocation of {int(found[1]) / 2**30:,.1f} GiB)"
    elif found := re.search(r"allocate ([0-9.]+ [KMGTP]?iB)", text):
        asked = f" (an allocation of {found[1]})"
    return (
        f"out of memory on {where}{asked}; lower --batch or the sizes asked for (--res, --size, "
        "--views, --n), or use a device with more memory; files written before it are whole"
    )


class UsageLine(click.ClickException):
    """A click usage error as one line, keeping click's exit code 2."""

    exit_code = 2

    @classmethod
    def of(cls, exc: click.UsageError) -> UsageLine:
        line = exc.format_message()
        if exc.ctx is not None:
            line += f" {exc.ctx.get_usage()} ('{exc.ctx.command_path} --help' says more)"
        return cls(line)


@contextmanager
def _usage_as_one_line() -> Iterator[None]:
    """Click's usage errors inside the block as :class:`UsageLine`; a group called without
    arguments still shows its help (click raises that as a usage error too)."""
    try:
        yield
    except click.exceptions.NoArgsIsHelpError:
        raise
    except click.UsageError as exc:
        raise UsageLine.of(exc) from None


def _flag(command: click.Command | None, field: str) -> str | None:
    """The long flag of ``command`` (or, for a group, of any of its verbs) that sets the
    parameter ``field``."""
    if command is None:
        return None
    for param in command.params:
        if isinstance(param, click.Option) and param.name == field:
            return max(param.opts, key=len)
    if isinstance(command, click.Group):
        for sub in command.commands.values():
            if found := _flag(sub, field):
                return found
    return None


def field_line(exc: FieldError, command: click.Command | None) -> str:
    """A core error about a field, said of the flag that set it (``--steps 0: ...``) when the
    verb has one, else as the library says it (``steps=0: ...``)."""
    flag = _flag(command, exc.field)
    if flag is None:
        return str(exc)
    value = exc.value
    if isinstance(value, bool):  # a flag says itself: --resume, not --resume True
        return f"{flag}: {exc.problem}"
    shown = " ".join(map(str, value)) if isinstance(value, list | tuple) else value
    return f"{flag} {shown}: {exc.problem}"


class MdGroup(click.Group):
    """Turns :class:`MdError` from any verb into one ``Error:`` line and exit code 1 (a
    :class:`FieldError` named by the verb's flag for the field), an allocation that failed
    into one line too, a usage error into one line and exit code 2 (click's three), and
    Ctrl-C into one line and exit code 130 (128 + SIGINT, what shells report)."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        with _usage_as_one_line():  # md's own options: `md --bogus`
            return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context):
        try:
            with _usage_as_one_line():  # the verbs', parsed here, nested groups' included
                return super().invoke(ctx)
        except FieldError as exc:
            verb = self.get_command(ctx, ctx.invoked_subcommand or "")
            raise click.ClickException(field_line(exc, verb)) from None
        except MdError as exc:
            raise click.ClickException(str(exc)) from None
        except KeyboardInterrupt:
            click.echo("md: interrupted", err=True)
            ctx.exit(130)
        except (RuntimeError, MemoryError) as exc:
            if (line := out_of_memory(exc)) is None:
                raise
            raise click.ClickException(line) from None


@click.group(cls=MdGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="md")
def cli() -> None:
    """meshdiffusion: generate 3D meshes with diffusion models on tet grids.

    \b
    Example, the whole pipeline on procedural chairs:
      md shapes --family chair --n 20 --out chairs
      md fit chairs --out grids --res 32
    """


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    click.echo(f"md: warning: {message}", err=True)


def build_cli() -> click.Group:
    from mdcore import registry

    for module_name in COMMAND_MODULES:
        cli.add_command(importlib.import_module(module_name).command)
    registry.default().add_commands(cli)
    return cli


@contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """Hold Ctrl-C until the block ends, then raise it. Libraries md imports catch every
    exception around their optional imports (trimesh: BaseException), so a Ctrl-C landing
    mid-import was swallowed and md ran on, half-imported. (A handler, not a signal mask:
    numpy's BLAS threads, already running, would take a masked signal for the process.)"""
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield  # Ctrl-C ignored or handled by whoever started md: leave it so
        return
    caught: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if caught:
        raise KeyboardInterrupt


def main() -> None:
    warnings.showwarning = _show_warning
    try:
        with _ctrl_c_held():
            app = build_cli()
    except MdError as exc:
        click.echo(f"Error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("md: interrupted", err=True)
        sys.exit(130)
    app(prog_name="md")


if __name__ == "__main__":
    main()
