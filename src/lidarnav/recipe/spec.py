"""Reading a recipe: a TOML file in, the `lidarnav` commands it stands for out.

    [recipe]      name, description; keep_scans = false deletes a drive's raw scans once its
                  cache is prepared (a drive's scans are about 2.5 GB a km, its cache a tenth)
    [[drives]]    a group of drives: name, towns, role ("train", or "val" for the validation
                  cache that picks best.pt: dev towns only), seed_offset, and any option of
                  `lidarnav simulate` (km, cruise_speed, steer_noise, swerve_every, seek_turns,
                  gps_sigma, ...). towns is a list of town names or "train-1..20" ranges; each
                  drive's seed is its town's number plus seed_offset unless `seed` is given. A
                  list given to a one-value option is cycled over the group's towns.
    [prepare]     options of `lidarnav prepare` (voxel_size, map_route_points, localise, ...)
    [train]       name (the model's, default "nav"), config (a preset, or a JSON file named
                  relative to the recipe) and set, a
                  table of `lidarnav train --set` overrides
    [variants.X]  an ablation model X: set (overrides on top of [train]'s), optionally config,
                  and prepare (options on top of [prepare]'s: the variant then trains on caches of
                  its own, e.g. another voxel size)
    [deploy]      options of `lidarnav drive` that make the deployment setting (fusion window,
                  lead, ...): given to every evaluation, which may not set them itself
    [[evaluate]]  an evaluation: name, models (default the [train] model; "*" for all), and
                  options of `lidarnav drive` (split, suite, failures, fusion, seeds, ...)

Keys are the commands' option names with underscores (`--steer-noise` is steer_noise); a key no
command knows, a value it refuses, a test-split town among the drives or a validation drive
outside the dev towns is an error naming the table and the key, before anything runs.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from lidarnav.sim import splits

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

DRIVE_ROLES = ("train", "val")
# options the reproduce command sets itself (inputs, outputs, parallelism)
_OWN = {"simulate": {"town", "out"}, "prepare": {"drives", "out", "maps_from"},
        "drive": {"checkpoint", "json", "report", "workers"}}
_RANGE = re.compile(r"^(train|dev)-(\d+)\.\.(\d+)$")


class RecipeError(ValueError):
    """A recipe that cannot run: the message names the file, the table and the key."""


@dataclass(frozen=True)
class DriveSpec:
    """One drive to simulate: its folder name, town, role and `lidarnav simulate` options."""

    name: str
    town: str
    role: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class ModelSpec:
    """One model to train: its name, preset or config file, `--set` overrides and the
    `lidarnav prepare` options of the caches it trains on."""

    name: str
    config: str
    overrides: tuple[str, ...]
    prepare: tuple[str, ...]


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation: its name, the models it drives and its `lidarnav drive` options."""

    name: str
    models: tuple[str, ...]
    args: tuple[str, ...]


@dataclass(frozen=True)
class Recipe:
    """A recipe read and checked; models[0] is the recipe's model, the rest its variants."""

    path: Path
    name: str
    description: str
    keep_scans: bool
    drives: tuple[DriveSpec, ...]
    models: tuple[ModelSpec, ...]
    deploy: tuple[str, ...]
    evaluations: tuple[EvalSpec, ...]


def _subparser(add: Callable) -> argparse.ArgumentParser:
    """The parser of one `lidarnav` sub-command, built by its add_* function."""
    sub = argparse.ArgumentParser(prog="lidarnav").add_subparsers()
    add(sub)
    return next(iter(sub.choices.values()))


def _parsers() -> dict[str, argparse.ArgumentParser]:
    from lidarnav.data.prepare import add_prepare
    from lidarnav.eval.commands import add_drive
    from lidarnav.sim.simulate import add_simulate

    return {"simulate": _subparser(add_simulate), "prepare": _subparser(add_prepare), "drive": _subparser(add_drive)}


def options_argv(parser: argparse.ArgumentParser, command: str, table: dict, where: str) -> list[str]:
    """A table of `command`'s options (keys the options' dests) as its command-line arguments."""
    actions = {a.dest: a for a in parser._actions if a.option_strings}
    argv = []
    for key, value in table.items():
        action = actions.get(key)
        if action is None or key in _OWN.get(command, ()):
            known = ", ".join(sorted(set(actions) - _OWN.get(command, set()) - {"help"}))
            raise RecipeError(f"{where}: {key!r} is no option of lidarnav {command} (options: {known})")
        flags = action.option_strings
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse.BooleanOptionalAction)):
            if not isinstance(value, bool):
                raise RecipeError(f"{where}: {key} takes true or false, not {value!r}")
            if isinstance(action, argparse.BooleanOptionalAction):
                argv.append(flags[0] if value else flags[1])
            elif value == isinstance(action, argparse._StoreTrueAction):
                argv.append(flags[0])
            continue
        values = value if isinstance(value, list) else [value]
        if isinstance(action, argparse._AppendAction):
            argv += [part for v in values for part in (flags[0], str(v))]
        elif action.nargs in ("+", "*"):
            argv += [flags[0], *map(str, values)]
        elif isinstance(value, list):
            raise RecipeError(f"{where}: {key} takes one value, not a list")
        else:
            argv += [flags[0], str(value)]
    return argv


def check_argv(parser: argparse.ArgumentParser, argv: list[str], where: str, required: list[str]) -> None:
    """Refuse arguments the command itself would refuse (argparse prints why on stderr)."""
    try:
        parser.parse_args(required + argv)
    except SystemExit:
        raise RecipeError(f"{where}: lidarnav {parser.prog.split()[-1]} refuses {' '.join(argv)}") from None


def expand_towns(towns, where: str) -> list[str]:
    """A group's towns: names, integers (training towns) and "train-1..20" ranges, in order."""
    out = []
    for town in towns if isinstance(towns, list) else [towns]:
        town = f"train-{town}" if isinstance(town, int) else str(town)
        match = _RANGE.match(town)
        if match:
            kind, first, last = match.group(1), int(match.group(2)), int(match.group(3))
            if last < first:
                raise RecipeError(f"{where}: empty town range {town!r}")
            out += [f"{kind}-{i}" for i in range(first, last + 1)]
            continue
        try:
            out.append(splits.check_town(town))
        except ValueError as e:
            raise RecipeError(f"{where}: {e}") from None
    if len(set(out)) != len(out):
        raise RecipeError(f"{where}: a town is named twice")
    return out


def _town_number(town: str) -> int:
    """A procedural town's number (0 for the track, a real extract or a file)."""
    kind, dash, index = town.partition("-")
    return int(index) if dash and index.isdigit() else 0


def _drives(groups: list, parser: argparse.ArgumentParser, where: str) -> list[DriveSpec]:
    drives, names = [], set()
    for n, group in enumerate(groups):
        group = dict(group)
        at = f"{where}: [[drives]] #{n + 1}"
        name = str(group.pop("name", ""))
        if not re.fullmatch(r"[A-Za-z0-9_.]+(-[A-Za-z0-9_.]+)*", name):
            raise RecipeError(f"{at}: needs a name of letters, digits, '.', '_' and '-'")
        at = f"{where}: [[drives]] {name}"
        if "towns" not in group or "km" not in group:
            raise RecipeError(f"{at}: needs towns and km")
        towns = expand_towns(group.pop("towns"), at)
        role = group.pop("role", "train")
        offset = group.pop("seed_offset", 0)
        if role not in DRIVE_ROLES or not isinstance(offset, int):
            raise RecipeError(f"{at}: role must be one of {DRIVE_ROLES} and seed_offset an integer")
        for town in towns:
            split = splits.split_of(town)
            if split == "test":
                raise RecipeError(f"{at}: {town} is of the test split, which only reports: no drive is simulated there")
            if role == "val" and split != "dev":
                raise RecipeError(f"{at}: validation drives pick best.pt, so they come from dev towns, not {town}")
            if role == "train" and split == "dev":
                raise RecipeError(f"{at}: {town} is a dev town, where models are chosen: train in train-<i> towns")
        cycled = {k: v for k, v in group.items() if isinstance(v, list)}
        for i, town in enumerate(towns):
            table = {**group, **{k: v[i % len(v)] for k, v in cycled.items()}}
            table.setdefault("seed", _town_number(town) + offset)
            argv = options_argv(parser, "simulate", table, at)
            # a training town goes by its number, so that --diagonals shapes it as `lidarnav simulate --town N`
            arg_town = str(_town_number(town)) if town.startswith("train-") else town
            check_argv(parser, argv, at, ["--town", arg_town, "--out", "x"])
            drive = DriveSpec(f"{name}-{town}" if not town.endswith(splits.OSM_SUFFIXES) else f"{name}-{Path(town).name.split('.')[0]}",
                              arg_town, role, tuple(argv))
            if drive.name in names:
                raise RecipeError(f"{at}: drive {drive.name} is named twice")
            names.add(drive.name)
            drives.append(drive)
    if not any(d.role == "train" for d in drives) or not any(d.role == "val" for d in drives):
        raise RecipeError(f"{where}: needs training drives and validation (role = \"val\") drives")
    return drives


def _override(key: str, value) -> str:
    return f"{key}={value if isinstance(value, str) else json.dumps(value)}"


def _models(data: dict, parser: argparse.ArgumentParser, where: str, folder: Path) -> list[ModelSpec]:
    from lidarnav.train.config import PRESETS, load_config

    train = dict(data.get("train", {}))
    base = train.pop("set", {})
    name = train.pop("name", "nav")
    config = train.pop("config", "cpu")
    if train:
        raise RecipeError(f"{where}: [train] takes name, config and set, not {sorted(train)}")
    prepare = dict(data.get("prepare", {}))
    specs = [(name, config, base, prepare, "[train]")]
    for variant, table in data.get("variants", {}).items():
        table = dict(table)
        extra = table.pop("set", {})
        own_config = table.pop("config", config)
        own_prepare = table.pop("prepare", {})
        if table:
            raise RecipeError(f"{where}: [variants.{variant}] takes set, config and prepare, not {sorted(table)}")
        specs.append((variant, own_config, {**base, **extra}, {**prepare, **own_prepare}, f"[variants.{variant}]"))
    models = []
    for name, config, overrides, prepare, at in specs:
        if config not in PRESETS:  # a settings file, named relative to the recipe
            config = str((folder / config).resolve())
        pairs = tuple(_override(k, v) for k, v in overrides.items())
        argv = options_argv(parser, "prepare", prepare, f"{where}: {at} (prepare)")
        check_argv(parser, argv, f"{where}: {at} (prepare)", ["d", "--out", "c"])
        voxel_size = parser.parse_args(["d", "--out", "c"] + argv).voxel_size
        try:
            trained = load_config(config).with_overrides(pairs)
        except ValueError as e:
            raise RecipeError(f"{where}: {at}: {e}") from None
        if trained.voxel_size != voxel_size:
            raise RecipeError(f"{where}: {at}: trains at voxel_size {trained.voxel_size} on caches of "
                              f"{voxel_size} (prepare voxel_size)")
        if trained.init or trained.init_encoder:
            raise RecipeError(f"{where}: {at}: a recipe trains from nothing; init and init_encoder are not allowed")
        models.append(ModelSpec(name, config, pairs, tuple(argv)))
    if len({m.name for m in models}) != len(models):
        raise RecipeError(f"{where}: a model name is used twice")
    return models


def _evaluations(data: dict, parser: argparse.ArgumentParser, models: list[ModelSpec], where: str):
    deploy_table = dict(data.get("deploy", {}))
    deploy = options_argv(parser, "drive", deploy_table, f"{where}: [deploy]")
    evaluations, names = [], set()
    for n, table in enumerate(data.get("evaluate", [])):
        table = dict(table)
        name = str(table.pop("name", f"eval{n + 1}"))
        at = f"{where}: [[evaluate]] {name}"
        wanted = table.pop("models", [models[0].name])
        wanted = [m.name for m in models] if wanted == "*" else wanted
        unknown = set(wanted) - {m.name for m in models}
        if unknown:
            raise RecipeError(f"{at}: no model named {sorted(unknown)} (models: {', '.join(m.name for m in models)})")
        clash = set(table) & set(deploy_table)
        if clash:
            raise RecipeError(f"{at}: {sorted(clash)} belong to the deployment setting ([deploy]), the same in every evaluation")
        argv = options_argv(parser, "drive", table, at)
        check_argv(parser, deploy + argv, at, [])
        if name in names:
            raise RecipeError(f"{at}: the name is used twice")
        names.add(name)
        evaluations.append(EvalSpec(name, tuple(wanted), tuple(argv)))
    return deploy, evaluations


def load_recipe(path: str | Path) -> Recipe:
    """Read and check the recipe at `path` (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise RecipeError(f"recipe {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{path}: not valid TOML: {e}") from None
    where = str(path)
    unknown = set(data) - {"recipe", "drives", "prepare", "train", "variants", "deploy", "evaluate"}
    if unknown:
        raise RecipeError(f"{where}: unknown tables {sorted(unknown)}")
    head = dict(data.get("recipe", {}))
    name, description = str(head.pop("name", path.stem)), str(head.pop("description", ""))
    keep_scans = head.pop("keep_scans", True)
    if head or not isinstance(keep_scans, bool):
        raise RecipeError(f"{where}: [recipe] takes name, description and keep_scans (true or false)")
    parsers = _parsers()
    drives = _drives(data.get("drives", []), parsers["simulate"], where)
    models = _models(data, parsers["prepare"], where, path.parent)
    deploy, evaluations = _evaluations(data, parsers["drive"], models, where)
    return Recipe(path, name, description, keep_scans, tuple(drives), tuple(models), tuple(deploy), tuple(evaluations))

