"""Every ``evta`` sub-command's options come from its config dataclasses (``CONFIGS`` of its module): each field
with help is an option of the command, the command has no option that is not a field, and where a command has
presets (``CONFIG_PRESETS``) a flag given on the command line beats the preset even when it equals the default.
Also the shapes the generator in :mod:`evta.config` makes beyond ``--name VALUE``."""

from __future__ import annotations

import argparse
import dataclasses
import importlib

import pytest

from evta.cli import COMMANDS
from evta.config import (
    add_dataclass_arguments,
    dataclass_from_args,
    explicit_fields,
    flat_dict,
    flat_fields,
    nested,
    opt,
    option_fields,
    required,
    same_as,
)


def _module(command: str):
    try:
        return importlib.import_module(COMMANDS[command][0])
    except ModuleNotFoundError as exc:  # an optional extra this environment lacks
        pytest.skip(f"{command}: {exc}")


def _parser(command: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"evta {command}")
    _module(command).add_arguments(parser)
    return parser


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _fields(module) -> dict[str, dataclasses.Field]:
    """The fields of the module's configs with help, by name (a field without help is not an option), the fields
    their nested configs expose included."""
    return {f.name: f for cls in module.CONFIGS for _, f, _, _ in option_fields(cls)}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_the_command_module_names_its_configs(command):
    module = _module(command)
    configs = getattr(module, "CONFIGS", None)
    assert isinstance(configs, tuple) and configs, f"{COMMANDS[command][0]} has no CONFIGS"
    assert all(dataclasses.is_dataclass(cls) and isinstance(cls, type) for cls in configs)
    if "preset" in _fields(module):  # a command with presets says what they set, and how its configs are built
        assert callable(module.configs_from_args) and module.CONFIG_PRESETS


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_config_field_is_an_option_and_every_option_a_field(command):
    module = _module(command)
    parser = _parser(command)
    for cls in module.CONFIGS:
        for _, field, _, _ in option_fields(cls):
            if field.metadata.get("positional"):
                assert any(a.dest == field.name and not a.option_strings for a in parser._actions), field.name
            else:
                action = parser._option_string_actions.get(_flag(field.name))
                assert action is not None and action.dest == field.name, f"{cls.__name__}.{field.name}"
    fields = _fields(module)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        field = fields.get(action.dest)
        assert field is not None, f"{action.option_strings or action.dest}: not a config field"
        # and only the option strings the field makes: --name (--no-name for a bool) and its aliases
        names = [_flag(field.name), *field.metadata.get("aliases", ())]
        allowed = set(names) | {"--no-" + n[2:] for n in names}
        assert set(action.option_strings) <= allowed, action.option_strings


def _preset_commands() -> list[str]:
    names = []
    for command, (module_name, _) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue
        if hasattr(module, "CONFIG_PRESETS"):
            names.append(command)
    return names


def _required_argv(parser: argparse.ArgumentParser) -> list[str]:
    """Placeholder values for the required options and positionals."""
    argv: list[str] = []
    for action in parser._actions:
        if not action.required:
            continue
        value = str(action.choices[0]) if action.choices else ("1" if action.type in (int, float) else "x")
        values = [value] * (action.nargs if isinstance(action.nargs, int) else 1)
        argv += [action.option_strings[0], *values] if action.option_strings else values
    return argv


def _explicit(parser: argparse.ArgumentParser, dest: str, value) -> list[str] | None:
    """The command line that gives option ``dest`` the value ``value``; None where none can (not an option, None,
    an empty list)."""
    action = next((a for a in parser._actions if a.dest == dest and a.option_strings), None)
    if action is None or value is None:
        return None
    flag = action.option_strings[0]
    if isinstance(action, argparse.BooleanOptionalAction):
        return [flag if value else "--no-" + flag[2:]]
    if isinstance(value, (list, tuple)):
        return [flag, *map(str, value)] if value else None
    return [flag, str(value)]


def test_the_preset_commands():
    assert {"demo", "train-dist"} <= set(_preset_commands())


@pytest.mark.parametrize("command", _preset_commands())
def test_an_explicit_flag_equal_to_its_default_beats_the_preset(command):
    module = _module(command)
    parser = _parser(command)
    base = _required_argv(parser)
    checked = 0
    for preset, per_class in module.CONFIG_PRESETS.items():
        plain = module.configs_from_args(parser.parse_args([*base, "--preset", preset]))
        for cls, values in per_class.items():
            fields = {f.name for f in dataclasses.fields(cls)} | {f.name for _, f, _, _ in option_fields(cls)}
            for name, value in values.items():
                if name not in fields:  # e.g. a model setting of the preset that no option of this class sets
                    continue
                default = parser.get_default(name)
                argv = _explicit(parser, name, default)
                if argv is None or default == value:  # not an option, or no explicit default to give
                    continue
                at_default = dataclasses.replace(plain[cls], **{name: default})
                assert getattr(plain[cls], name) != getattr(at_default, name), f"{preset} does not set {name}"
                given = module.configs_from_args(parser.parse_args([*base, "--preset", preset, *argv]))
                assert given[cls] == at_default, f"--preset {preset} {' '.join(argv)}"
                checked += 1
    assert checked, f"{command}: no preset value that an explicit default could override"


# ---------------------------------------------------------------------- generator shapes
@dataclasses.dataclass
class _Shapes:
    src: str = required("input", positional=True)
    stores: list[str] = required("one or more", nargs="+")
    size: tuple[int, int] | None = opt(None, "exactly two", nargs=2, metavar=("H", "W"))
    keys: list[str] | None = opt(None, "optional list (default: all)")
    band: tuple[float, float] = opt((0.3, 0.7), "two floats", nargs=2)
    truncate: bool = opt(True, "--no-truncate turns it off")


@dataclasses.dataclass
class _Shared:
    stores: list[str] = same_as(_Shapes, "stores")
    band: tuple[float, float] = same_as(_Shapes, "band", help="other help")


def _shapes(argv: list[str]) -> _Shapes:
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, _Shapes)
    return dataclass_from_args(_Shapes, parser.parse_args(argv))


def test_the_generator_makes_positionals_nargs_and_optional_lists():
    cfg = _shapes(["in", "--stores", "a", "b"])
    assert (cfg.src, cfg.stores, cfg.size, cfg.keys, cfg.band, cfg.truncate) == ("in", ["a", "b"], None, None,
                                                                                  (0.3, 0.7), True)
    cfg = _shapes(["--stores", "a", "--size", "3", "4", "--keys", "k", "--band", "0.1", "0.9", "--no-truncate",
                   "in"])
    assert (cfg.size, cfg.keys, cfg.band, cfg.truncate) == ((3, 4), ["k"], (0.1, 0.9), False)
    assert _shapes(["in", "--stores", "a", "--keys"]).keys == []
    for bad in (["--stores", "a"], ["in", "--stores"], ["in", "--stores", "a", "--size", "3"]):
        with pytest.raises(SystemExit):
            _shapes(bad)


def test_same_as_keeps_a_required_field_required():
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, _Shared)
    assert parser._option_string_actions["--stores"].required
    assert parser._option_string_actions["--band"].nargs == 2
    args = parser.parse_args(["--stores", "s", "--band", "0.2", "0.8"])
    assert dataclass_from_args(_Shared, args) == _Shared(["s"], (0.2, 0.8))
    assert explicit_fields(_Shared, parser.parse_args(["--stores", "s"])) == {"stores": ["s"]}
    with pytest.raises(SystemExit):
        parser.parse_args([])


@dataclasses.dataclass
class _Inner:
    width: int = opt(8, "inner width")
    depth: int = opt(2, "inner depth")
    hidden: str = opt("x", "not an option of the outer config")


@flat_fields
@dataclasses.dataclass
class _Outer:
    name: str = opt("a", "outer name")
    inner: _Inner = nested(lambda: _Inner(width=16), skip=("hidden",))


def test_a_nested_config_flattens_into_options_keywords_and_attributes():
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, _Outer)
    assert {"--name", "--width", "--depth"} <= set(parser._option_string_actions)
    assert "--hidden" not in parser._option_string_actions and "--inner" not in parser._option_string_actions
    assert parser.get_default("width") == 16  # the nested config's default, not the inner field's
    args = parser.parse_args(["--depth", "3"])
    cfg = dataclass_from_args(_Outer, args)
    assert cfg.inner == _Inner(width=16, depth=3) and (cfg.width, cfg.depth) == (16, 3)
    assert explicit_fields(_Outer, args) == {"depth": 3}
    # flat keywords (and saved dicts of either layout) build the nested config; attributes read and write it
    assert _Outer(width=4).inner == _Inner(width=4) and _Outer(inner={"depth": 5}).inner.depth == 5
    assert dataclasses.replace(_Outer(), depth=7).inner == _Inner(width=16, depth=7)
    cfg.width = 9
    assert cfg.inner.width == 9 and flat_dict(cfg) == {"name": "a", "width": 9, "depth": 3}
    assert same_as(_Outer, "depth").default == 2


def test_train_options_keep_their_names_with_the_nested_configs():
    from evta.training.config import TrainConfig

    parser = _parser("train")
    cfg = dataclass_from_args(TrainConfig, parser.parse_args(["--store", "s", "--out", "o", "--method", "mc",
                                                               "--d-model", "64", "--ema-every", "4"]))
    assert (cfg.objective.method, cfg.model.d_model, cfg.objective.ema_every) == ("mc", 64, 4)
    flat = cfg.to_dict()
    assert "objective" not in flat and flat["d_model"] == 64 and TrainConfig(**flat) == cfg
    assert TrainConfig(**dataclasses.asdict(cfg)) == cfg  # a nested saved config loads too
    # an option added to a nested config is an option of every command that exposes the whole config
    state_only = dataclasses.replace(cfg.model, obs_set="privileged")
    assert parser.get_default("image_encoder") == "conv"
    assert state_only.model_config({"state": {"kind": "vector", "shape": [2]}}, 5, 2).image_encoder == "conv"
    with pytest.raises(ValueError, match="TrainConfig.image_encoder: unknown image encoder 'vit'"):
        TrainConfig(image_encoder="vit")
    logged = {k: v for k, v in TrainConfig().to_dict().items() if k != "image_encoder"}  # logged before it existed
    assert TrainConfig().same_run(logged)


def test_each_command_is_a_module_of_the_cli_package_and_python_m_runs_it():
    import subprocess
    import sys

    for command, (module_name, _) in COMMANDS.items():
        assert module_name.startswith("evta.cli."), f"{command}: {module_name} is not in evta.cli"
    proc = subprocess.run([sys.executable, "-m", "evta.cli", "train", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "--store" in proc.stdout and "--method" in proc.stdout, proc.stderr[-2000:]
    proc = subprocess.run([sys.executable, "-m", "evta.cli", "no-such-command"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2


def test_a_repeated_option_collects_one_item_per_use():
    import argparse
    import dataclasses

    from evta.config import add_dataclass_arguments, dataclass_from_args, explicit_fields, opt

    @dataclasses.dataclass
    class Repeats:
        arm: list[str] = opt([], "one per use", repeat=True)
        sizes: list[int] = opt([1], "one per use", repeat=True)

    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, Repeats)
    args = parser.parse_args(["--arm", "a=src", "--arm", "b=src", "--sizes", "3"])
    cfg = dataclass_from_args(Repeats, args)
    assert cfg.arm == ["a=src", "b=src"] and cfg.sizes == [3]  # the first use replaces the default
    assert set(explicit_fields(Repeats, args)) == {"arm", "sizes"}
    assert dataclass_from_args(Repeats, parser.parse_args([])) == Repeats()
