"""The ``genls`` command: a typer root app with one module per subcommand.

Command modules import only typer at module level; torch, open_clip and cv2 are imported inside
the command functions so that ``genls --help`` and shell completion stay fast.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from types import ModuleType

import typer
import typer.core

from genls_cli import __version__, signals
from genls_cli.errors import GenlsError


def click_module() -> ModuleType:
    """The click that typer runs on, found through typer's own command class: the installed click
    for typer < 0.26, the copy typer bundles from 0.26 on (there ``import click`` would be another
    click, or none, whose exceptions and classes typer never uses)."""
    base = next(c for c in typer.core.TyperCommand.__mro__[1:] if c.__name__ == "Command")
    return importlib.import_module(base.__module__.rpartition(".")[0])


click = click_module()


def option_choices(param) -> list[str]:
    """The values a choice option takes (Enum values, as typer passes them on): click's Choice
    type before typer 0.26, typer's type descriptor after."""
    choices = getattr(getattr(param, "type", None), "choices", None)
    if choices is None:
        choices = getattr(getattr(param, "type_descriptor", None), "choices", None)
    return [str(getattr(c, "value", c)) for c in choices or ()]


# (command name, module under genls_cli.commands, function name). A command is listed here only
# once it works end to end.
COMMANDS: list[tuple[str, str, str]] = [
    ("synth", "synth", "synth"),
    ("preprocess", "preprocess", "preprocess"),
    ("ae-pretrain", "ae_pretrain", "ae_pretrain"),
    ("ae-ablate", "ae_ablate", "ae_ablate"),
    ("ae-eval", "ae_info", "ae_eval"),
    ("ae-info", "ae_info", "ae_info"),
    ("fit-rgb", "fit_rgb", "fit_rgb"),
    ("fit-lang", "fit_lang", "fit_lang"),
    ("import", "import_field", "import_field"),
    ("query", "query", "query"),
    ("eval", "eval", "evaluate"),
    ("pca-viz", "pca_viz", "pca_viz"),
    ("render", "render", "render"),
    ("view", "view", "view"),
    ("demo", "demo", "demo"),
]

app = typer.Typer(
    name="genls",
    help="Build and query open-vocabulary 3D language fields with Gaussian Splatting (Gen-LangSplat).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"genls {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Build and query open-vocabulary 3D language fields with Gaussian Splatting (Gen-LangSplat)."""


def flowing(doc: str) -> str:
    """A command's docstring as --help shows it: the lines of each paragraph joined (rich wraps
    them to the terminal, and keeps a docstring's own line breaks), indented lines (examples) and
    bullets kept on lines of their own."""
    paragraphs = []
    for para in inspect.cleandoc(doc or "").split("\n\n"):
        lines = para.split("\n")
        out = [lines[0]]
        for line in lines[1:]:
            if line.startswith((" ", "- ", "* ")) or out[-1].endswith(":"):
                out.append(line)
            else:
                out[-1] += " " + line
        paragraphs.append("\n".join(out))
    return "\n\n".join(paragraphs)


for _name, _module, _func in COMMANDS:
    _fn = getattr(importlib.import_module(f"genls_cli.commands.{_module}"), _func)
    app.command(_name, help=flowing(_fn.__doc__))(_fn)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors (bad input, bad flags) become one line on stderr and a
    non-zero exit, never a traceback or a usage box. SIGTERM is handled as Ctrl-C (exit 143)."""
    previous = signals.install()
    try:
        _run(argv)
    finally:
        signals.restore(previous)


def _run(argv: list[str] | None) -> None:
    try:
        rv = app(prog_name="genls", args=argv, standalone_mode=False)
    except click.ClickException as e:  # usage errors: unknown flag, bad value, missing argument
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError":  # `genls` or `genls CMD` alone: the help was shown
            sys.exit(2)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        _fail(choice_message(e) or f"{where}{e.format_message()}{hint}", getattr(e, "exit_code", 2))
    except typer.Abort:
        _fail(signals.stopped_by(), signals.exit_code())
    except GenlsError as e:
        _fail(str(e), e.exit_code)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        _fail(f"{where}{e.strerror or e}", 2)
    except KeyboardInterrupt:
        _fail(signals.stopped_by(), signals.exit_code())
    except Exception as e:  # e.g. an ImportError when the signal came during an import
        if not _caused_by_interrupt(e):
            raise
        _fail(signals.stopped_by(), signals.exit_code())
    if rv == 130:  # typer turns a bare KeyboardInterrupt into exit code 130, whatever the signal
        _fail(signals.stopped_by(), signals.exit_code())
    if isinstance(rv, int) and rv:
        sys.exit(rv)


def choice_message(e: Exception) -> str | None:
    """A bad value of a choice flag as every genls error reads: ``--method magic: expected lift,
    gradient or lift+gradient`` (click says "Invalid value for '--method': 'magic' is not one of ...")."""
    import re

    param = getattr(e, "param", None)
    choices = option_choices(param)
    bad = re.search(r"'(.*)' is not one of", getattr(e, "message", "") or "")
    if not (choices and bad and getattr(param, "opts", None)):
        return None
    listed = ", ".join(choices[:-1]) + f" or {choices[-1]}" if len(choices) > 1 else choices[0]
    return f"{param.opts[0]} {bad.group(1)}: expected {listed}"


def _caused_by_interrupt(e: BaseException | None) -> bool:
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _fail(message: str, code: int) -> None:
    message = " ".join(message.split())
    sys.stderr.write(f"genls: error: {message}\n")
    sys.exit(code)
