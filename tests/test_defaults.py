"""Every default is written once: a flag built from a settings field (commands/_common.py
``setting_option``) shows the library's default and help, and the CLIP flags show models/clip.py's.

The reference is the library itself (the dataclass field or constant), read independently of the
typer function; the command side is click's parameter, the object --help prints from.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import typing
from enum import Enum

import pytest
import typer

from genls_cli.app import COMMANDS, app
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED
from genls_cli.pipeline_demo import DemoConfig
from genls_cli.settings import default_of, help_of

CLICK_COMMANDS = typer.main.get_command(app).commands


def command_function(name: str):
    (module, func) = next((m, f) for n, m, f in COMMANDS if n == name)
    return getattr(importlib.import_module(f"genls_cli.commands.{module}"), func)


def setting_options(name: str) -> dict[str, tuple[type, str]]:
    """Parameter name -> (settings class, field) for the options of command ``name`` built by setting_option."""
    hints = typing.get_type_hints(command_function(name), include_extras=True)
    found = {}
    for param, hint in hints.items():
        for meta in getattr(hint, "__metadata__", ()):
            if getattr(meta, "setting", None) is not None:
                found[param] = meta.setting
    return found


def same(cli, lib) -> bool:
    """A flag's default against the field's: a tuple field takes a comma list, an Enum flag its value."""
    if isinstance(cli, Enum):
        cli = cli.value
    if isinstance(lib, tuple) and isinstance(cli, str):
        return [float(t) for t in cli.split(",")] == [float(v) for v in lib]
    return type(cli) is type(lib) and cli == lib


@pytest.mark.parametrize("name", [n for n, _, _ in COMMANDS])
def test_every_setting_flag_shows_the_library_default_and_help(name):
    params = {p.name: p for p in CLICK_COMMANDS[name].params}
    for param, (cls, field) in setting_options(name).items():
        p = params[param]
        assert same(p.default, default_of(cls, field)), (
            f"genls {name} {p.opts[0]}: default {p.default!r}, the library's {cls.__name__}.{field} is "
            f"{default_of(cls, field)!r}"
        )
        assert p.help == help_of(cls, field), f"genls {name} {p.opts[0]}: help is not {cls.__name__}.{field}'s"
        if default_of(cls, field) is not None:
            assert p.show_default is not False, f"genls {name} {p.opts[0]}: --help hides its default"


def test_the_commands_with_library_settings_take_them_from_the_library():
    """The flags a settings dataclass owns are all built from it (a new literal default would not be)."""
    from genls_cli.ae.config import TrainConfig
    from genls_cli.fitting.rgb_config import RGBConfig
    from genls_cli.preprocess.run_config import FilterSettings, GeneratorSettings

    def owned(name, cls):
        return {f for c, f in setting_options(name).values() if c is cls}

    flagged = {f.name for f in dataclasses.fields(TrainConfig) if "help" in f.metadata}
    assert owned("ae-pretrain", TrainConfig) == flagged
    # --dims gives the k of each run, every run trains both methods, none starts from an --init, and
    # every run is measured on the held-out scenes it requires (no validation share)
    assert owned("ae-ablate", TrainConfig) == flagged - {"latent_dim", "method", "init", "val_share"}
    assert len(owned("fit-rgb", RGBConfig)) == 10
    assert owned("preprocess", GeneratorSettings) == {f for f in GeneratorSettings.__dataclass_fields__}
    assert owned("preprocess", FilterSettings) == {f for f in FilterSettings.__dataclass_fields__}


@pytest.mark.parametrize("name", [n for n, _, _ in COMMANDS])
def test_clip_flags_default_to_the_clip_module_constants(name):
    params = {p.name: p for p in CLICK_COMMANDS[name].params}
    if "clip_model" in params:
        assert params["clip_model"].default == DEFAULT_CLIP_MODEL
    if "clip_pretrained" in params:
        # the demo runs random-weight CLIP unless it is given weights (DemoConfig)
        expected = DemoConfig.clip_pretrained if name == "demo" else DEFAULT_CLIP_PRETRAINED
        assert params["clip_pretrained"].default == expected


def test_library_clip_defaults_are_the_clip_module_constants():
    from genls_cli.query.request import QueryRequest
    from genls_cli.viewer.session import open_session

    assert DemoConfig.clip_model == DEFAULT_CLIP_MODEL
    assert (QueryRequest.clip_model, QueryRequest.clip_pretrained) == (DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED)
    sig = inspect.signature(open_session)
    assert sig.parameters["clip_model"].default == DEFAULT_CLIP_MODEL
    assert sig.parameters["clip_pretrained"].default == DEFAULT_CLIP_PRETRAINED


def test_from_flags_takes_the_flags_named_like_fields_and_the_given_over_them():
    from genls_cli.fitting.rgb_config import RGBConfig
    from genls_cli.settings import from_flags

    flags = {"iterations": 7, "seed": 3, "background": "1,1,1", "output": "x.ply", "json_out": True}
    cfg = from_flags(RGBConfig, flags, background=(1.0, 1.0, 1.0))
    assert (cfg.iterations, cfg.seed, cfg.background) == (7, 3, (1.0, 1.0, 1.0))
    assert cfg.sh_degree == RGBConfig.sh_degree  # not a flag here: the field's default
