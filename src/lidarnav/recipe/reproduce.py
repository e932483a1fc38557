"""`lidarnav reproduce RECIPE --work DIR`: every stage of a recipe from an empty folder, resumably.

    stage     unit (one each)            output                               command
    simulate  drive                      DIR/drives/<drive>                   lidarnav simulate
    prepare   drive (x prepare setting)  DIR/caches/<drive> (DIR/caches-<model>/<drive>)  lidarnav prepare
    train     the model, each variant    DIR/runs/<model>, DIR/models/<model>.pt   lidarnav train
    evaluate  evaluation                 DIR/evaluate/<name>.json             lidarnav drive
    report    the recipe                 DIR/REPORT.md, DIR/report/<name>/    (tables, plots, times)

Every unit is the `lidarnav` command a person would type, run in a subprocess with its output in
DIR/logs/<stage>/<unit>.log. Drives are simulated and prepared one pipeline per drive, --workers
drives side by side (so that with keep_scans = false a drive's raw scans are gone as soon as its
caches are made; a variant with prepare settings of its own trains on caches of its own, named
after the first model that reads them); models train --workers at a time; evaluations run one after another, each with
--workers episode processes.

A unit's stamp (DIR/stamps/<stage>/<unit>.json) holds the digest of its settings (its command,
with DIR written as $WORK, and the digests of the units it reads). A unit whose stamp says done
with the same digest is skipped; one whose settings or inputs changed is run again, and so is
everything that reads it, each said with what changed; one interrupted is resumed where its command
resumes (prepare, train, drive) and started again where it does not (simulate). Stamps track
settings, not code: after changing the code, `--rerun STAGE` runs that stage and those after it
again. The time of every unit is kept in its stamp; the report gives the time per stage.
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from lidarnav.files import write_json
from lidarnav.models.checkpoint import file_sha256
from lidarnav.recipe.spec import Recipe, RecipeError, load_recipe

STAGES = ("simulate", "prepare", "train", "evaluate", "report")
SCANS = Path("velodyne_points") / "data"  # what keep_scans = false deletes once a drive's cache is made


class StageError(RuntimeError):
    """A unit that failed: the message names the stage, the unit, its command and its log."""


@dataclass
class Unit:
    """One piece of a stage: its command (after `lidarnav`), outputs, inputs and digest."""

    stage: str
    name: str
    argv: list[str]
    outputs: list[Path]
    inputs: list[Unit] = field(default_factory=list)
    resumable: bool = True  # its command picks up an interrupted run
    extra: list[str] = field(default_factory=list)  # arguments that change how, not what (--workers)
    content: list[str] = field(default_factory=list)  # digests of files the command names (a config file)
    digest: str = ""
    state: str = "run"  # kept, resume or run
    reason: str = ""


class Work:
    """The work folder: where each stage writes, the stamps, the logs."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root).resolve()

    def __truediv__(self, part: str) -> Path:
        return self.root / part

    def command(self, unit: Unit) -> list[str]:
        """A unit's command with DIR written as $WORK."""
        return [arg.replace(str(self.root), "$WORK") for arg in unit.argv]

    def settings(self, unit: Unit) -> list[str]:
        """What a unit's digest covers: its command, and the content of files it names."""
        return self.command(unit) + unit.content

    def stamp_path(self, unit: Unit) -> Path:
        return self.root / "stamps" / unit.stage / f"{unit.name}.json"

    def log_path(self, unit: Unit) -> Path:
        return self.root / "logs" / unit.stage / f"{unit.name}.log"

    def stamp(self, unit: Unit) -> dict | None:
        path = self.stamp_path(unit)
        try:
            return json.loads(path.read_text()) if path.exists() else None
        except json.JSONDecodeError:
            return None  # cut short: the unit counts as never run

    def write_stamp(self, unit: Unit, **fields) -> None:
        write_json(self.stamp_path(unit), {"stage": unit.stage, "unit": unit.name, "digest": unit.digest,
                                           "settings": self.settings(unit),
                                           "inputs": {f"{u.stage}/{u.name}": u.digest for u in unit.inputs},
                                           **fields})


def plan(recipe: Recipe, work: Work, workers: int = 1) -> dict[str, list[Unit]]:
    """Every unit of every stage, with its digest (states are set by `assess`)."""
    from lidarnav.train.config import PRESETS

    units: dict[str, list[Unit]] = {stage: [] for stage in STAGES}
    settings = {}  # each distinct prepare setting: the folder of its caches
    for model in recipe.models:
        settings.setdefault(model.prepare, "caches" if not settings else f"caches-{model.name}")
    caches: dict[tuple, dict[str, list[Unit]]] = {key: {"train": [], "val": []} for key in settings}
    made: dict[tuple, list[Unit]] = {key: [] for key in settings}  # each setting's caches, in drive order
    for drive in recipe.drives:
        sim = Unit("simulate", drive.name, ["simulate", "--town", drive.town, *drive.args, "--out", str(work / f"drives/{drive.name}")],
                   [work / f"drives/{drive.name}"], resumable=False)
        units["simulate"].append(sim)
        for key, folder in settings.items():
            out = work / f"{folder}/{drive.name}"
            suffix = "" if folder == "caches" else f"@{folder.removeprefix('caches-')}"
            prep = Unit("prepare", drive.name + suffix, ["prepare", str(sim.outputs[0]), *key, "--out", str(out)], [out], [sim])
            units["prepare"].append(prep)
            caches[key][drive.role].append(prep)
            made[key].append(prep)
    trained = {}
    for model in recipe.models:
        data, val = ([str(u.outputs[0]) for u in caches[model.prepare][role]] for role in ("train", "val"))
        argv = ["train", "--config", model.config, "--data", *data, "--val", *val,
                "--out", str(work / f"runs/{model.name}")] + (["--set", *model.overrides] if model.overrides else [])
        trained[model.name] = Unit("train", model.name, argv, [work / f"runs/{model.name}", work / f"models/{model.name}.pt"],
                                   made[model.prepare],
                                   content=[] if model.config in PRESETS else [file_sha256(model.config)])
        units["train"].append(trained[model.name])
    for ev in recipe.evaluations:
        checkpoints = [part for m in ev.models for part in ("--checkpoint", str(work / f"models/{m}.pt"))]
        units["evaluate"].append(Unit("evaluate", ev.name, ["drive", *checkpoints, *recipe.deploy, *ev.args,
                                                            "--json", str(work / f"evaluate/{ev.name}.json")],
                                      [work / f"evaluate/{ev.name}.json"], [trained[m] for m in ev.models],
                                      extra=["--workers", str(workers)]))
    units["report"].append(Unit("report", recipe.name, [str(u.outputs[0]) for u in units["evaluate"]],
                                [work / "REPORT.md"], units["evaluate"] + units["train"]))
    for stage in STAGES:
        for unit in units[stage]:
            text = json.dumps({"stage": stage, "settings": work.settings(unit),
                               "inputs": [u.digest for u in unit.inputs]})
            unit.digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return units


def _changes(old: dict, unit: Unit, work: Work) -> str:
    """What differs between a unit's stamp and its settings now, in a line."""
    before, now = old.get("settings", []), work.settings(unit)
    if before != now:
        parts = []
        for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(a=before, b=now, autojunk=False).get_opcodes():
            if tag != "equal":
                parts.append(f"{' '.join(before[i1:i2]) or '(nothing)'} -> {' '.join(now[j1:j2]) or '(nothing)'}")
        return "settings changed: " + "; ".join(parts)
    changed = [key for key, digest in {f"{u.stage}/{u.name}": u.digest for u in unit.inputs}.items()
               if old.get("inputs", {}).get(key) != digest]
    shown = ", ".join(changed[:3]) + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
    return f"its inputs changed ({shown})"


def assess(units: dict[str, list[Unit]], work: Work, rerun: str | None = None) -> None:
    """Set each unit's state (kept, resume or run) and why, from its stamp."""
    forced = set(STAGES[STAGES.index(rerun):]) if rerun else set()
    for stage in STAGES:
        for unit in units[stage]:
            stamp = work.stamp(unit)
            if stage in forced:
                unit.state, unit.reason = "run", f"--rerun {rerun}"
            elif stamp is None:
                unit.state, unit.reason = "run", "new" if not any(p.exists() for p in unit.outputs) else "no stamp: made again"
            elif stamp["digest"] != unit.digest:
                unit.state, unit.reason = "run", _changes(stamp, unit, work)
            elif stamp.get("state") != "done":
                unit.state, unit.reason = ("resume", "interrupted") if unit.resumable else ("run", "interrupted: started again")
            elif not all(p.exists() for p in unit.outputs):
                unit.state, unit.reason = "run", "its output is missing"
            else:
                unit.state, unit.reason = "kept", ""
    for prep in units["prepare"]:  # a cache to make needs its drive's scans
        sim = prep.inputs[0]
        if prep.state != "kept" and sim.state == "kept" and not (sim.outputs[0] / SCANS).is_dir():
            sim.state, sim.reason = "run", "its scans were deleted once its cache was made (keep_scans = false)"


def _run(unit: Unit, work: Work) -> float:
    """Run a unit's command (replacing its old outputs unless it resumes); its wall seconds."""
    if unit.state == "run":
        for path in unit.outputs:
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    for path in unit.outputs:
        path.parent.mkdir(parents=True, exist_ok=True)
    work.write_stamp(unit, state="running")
    argv = unit.argv
    log = work.log_path(unit)
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n$ lidarnav {shlex.join(argv + unit.extra)}\n")
        f.flush()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        code = subprocess.run([sys.executable, "-m", "lidarnav", *argv, *unit.extra], stdout=f,
                              stderr=subprocess.STDOUT, env=env).returncode
    wall = time.perf_counter() - start
    if code != 0:
        tail = "\n    ".join(log.read_text().splitlines()[-6:])
        raise StageError(f"stage {unit.stage}: {unit.name} failed (exit {code}): lidarnav {shlex.join(argv)}\n"
                         f"  log: {log}\n    {tail}")
    return wall


def _finish(unit: Unit, work: Work, wall: float, **fields) -> None:
    old = work.stamp(unit) or {}
    spent = wall + (old.get("wall_s", 0.0) if unit.state == "resume" else 0.0)
    work.write_stamp(unit, state="done", wall_s=round(spent, 1), **fields)


def _drive_pipeline(sim: Unit, preps: list[Unit], work: Work, keep_scans: bool, bars: dict) -> None:
    """Simulate a drive and prepare its caches, as far as each needs; then drop its scans if asked."""
    if sim.state != "kept":
        _finish(sim, work, _run(sim, work))
        bars["simulate"].update()
    for prep in preps:
        if prep.state == "kept":
            continue
        wall = _run(prep, work)
        if not any((prep.outputs[0] / "shards").glob("*")):
            raise StageError(f"stage prepare: {prep.name}: the cache {prep.outputs[0]} holds no samples; "
                             f"see {work.log_path(prep)}")
        _finish(prep, work, wall)
        bars["prepare"].update()
    if not keep_scans and (sim.outputs[0] / SCANS).is_dir():
        shutil.rmtree(sim.outputs[0] / SCANS)
        write_json(work.stamp_path(sim), {**work.stamp(sim), "scans_deleted": True})


def _train_unit(unit: Unit, work: Work) -> None:
    wall = _run(unit, work)
    run, model = unit.outputs
    history = json.loads((run / "history.json").read_text())
    best = min(history, key=lambda h: h["val_mae_mean"])
    tmp = model.with_name(model.name + ".tmp")
    shutil.copyfile(run / "best.pt", tmp)
    os.replace(tmp, model)
    _finish(unit, work, wall, best_epoch=best["epoch"], epochs=len(history),
            val_mae_mean=best["val_mae_mean"], sha256=file_sha256(model))


def _pool(jobs: Sequence, workers: int, work_fn) -> None:
    """Run work_fn over jobs, `workers` at a time; the first failure stops the rest (those running finish)."""
    if not jobs:
        return
    with ThreadPoolExecutor(max(1, min(workers, len(jobs)))) as pool:
        futures = [pool.submit(work_fn, job) for job in jobs]
        for future in as_completed(futures):
            if future.exception() is not None:
                for other in futures:
                    other.cancel()
                raise future.exception()


def stage_times(units: dict[str, list[Unit]], work: Work) -> dict[str, dict]:
    """Per stage: its units, and the seconds they took (their stamps' sum: work done, not wall)."""
    out = {}
    for stage in STAGES:
        stamps = [work.stamp(u) or {} for u in units[stage]]
        out[stage] = {"units": len(stamps), "unit_s": round(sum(s.get("wall_s", 0.0) for s in stamps), 1)}
    return out


def write_recipe_report(recipe: Recipe, units: dict[str, list[Unit]], work: Work, walls: dict[str, float]) -> Path:
    """DIR/REPORT.md: the models, the time per stage and every evaluation's tables; a report folder each."""
    from lidarnav import __version__
    from lidarnav.eval.report import suite_tables, write_report

    lines = [f"# Recipe {recipe.name}", "", recipe.description, "", f"lidarnav {__version__}; recipe file "
             f"`{recipe.path.name}`; work folder `$WORK`.", "", "## Models", "",
             "| model | config | overrides | kept epoch (of) | validation MAE (1/m) |", "|---|---|---|---|---|"]
    for unit, model in zip(units["train"], recipe.models):
        stamp = work.stamp(unit) or {}
        lines.append(f"| {model.name} | {model.config} | {' '.join(model.overrides) or '-'} | "
                     f"{stamp.get('best_epoch', '?')} ({stamp.get('epochs', '?')}) | {stamp.get('val_mae_mean', float('nan')):.5f} |")
    lines += ["", "The kept epoch is the one of the lowest validation MAE on the dev-town validation drives.", "",
              "## Time per stage", "", "| stage | units | time of its units (s) | wall in the last run (s) |", "|---|---|---|---|"]
    times = stage_times(units, work)
    for stage in STAGES[:-1]:
        lines.append(f"| {stage} | {times[stage]['units']} | {times[stage]['unit_s']:.0f} | {walls.get(stage, 0.0):.0f} |")
    lines.append("")
    lines.append("Simulate and prepare run as one pipeline per drive, so their wall is shared.")
    for unit, ev in zip(units["evaluate"], recipe.evaluations):
        data = json.loads(unit.outputs[0].read_text())
        folder = write_report(data, work / f"report/{ev.name}")
        lines += ["", f"## {ev.name}", "", f"`lidarnav {shlex.join(work.command(unit))}`; its report with the "
                  f"plots: `report/{ev.name}/{folder.name}`.", "", suite_tables(data["results"])]
    out = work / "REPORT.md"
    write_json(work / "timings.json", {"stages": times, "last_run_wall_s": walls})
    tmp = out.with_name(".REPORT.md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    return out


def reproduce(recipe: Recipe, work: Work, workers: int = 1, rerun: str | None = None,
              until: str = "report", dry_run: bool = False) -> dict[str, list[Unit]]:
    """Run the recipe's stages up to `until` in `work` (see the module docstring); the units."""
    units = plan(recipe, work, workers)
    assess(units, work, rerun)
    last = STAGES.index(until)
    for stage in STAGES[:last + 1]:
        todo = [u for u in units[stage] if u.state != "kept"]
        print(f"{stage}: {len(units[stage]) - len(todo)} of {len(units[stage])} kept"
              + (f", {len(todo)} to run" if todo else ""))
        for unit in todo:
            print(f"  {unit.name}: {unit.state} ({unit.reason})" + (f"\n    lidarnav {shlex.join(work.command(unit))}" if dry_run and stage != "report" else ""))
    if dry_run:
        return units
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))
    walls: dict[str, float] = {}
    start = time.perf_counter()
    pairs = [(s, [p for p in units["prepare"] if p.inputs[0] is s]) for s in units["simulate"]]
    pairs = [(s, ps) for s, ps in pairs if s.state != "kept" or (last >= 1 and any(p.state != "kept" for p in ps))]
    if pairs:
        with tqdm(total=len(units["simulate"]), initial=sum(s.state == "kept" for s in units["simulate"]),
                  desc="simulate", unit="drive", position=0) as sim_bar, \
             tqdm(total=len(units["prepare"]), initial=sum(p.state == "kept" for p in units["prepare"]), desc="prepare",
                  unit="cache", position=1, disable=last < 1) as prep_bar:
            if last == 0:
                _pool([s for s, _ in pairs if s.state != "kept"], workers, lambda s: (_finish(s, work, _run(s, work)), sim_bar.update()))
            else:
                _pool(pairs, workers, lambda pair: _drive_pipeline(*pair, work, recipe.keep_scans,
                                                                   {"simulate": sim_bar, "prepare": prep_bar}))
        walls["simulate"] = walls["prepare"] = time.perf_counter() - start
    for stage in STAGES[2:last + 1]:
        todo = [u for u in units[stage] if u.state != "kept"]
        if not todo:
            continue
        start = time.perf_counter()
        with tqdm(total=len(units[stage]), initial=len(units[stage]) - len(todo), desc=stage,
                  unit={"train": "model", "evaluate": "evaluation"}.get(stage, stage)) as bar:
            if stage == "train":
                _pool(todo, workers, lambda u: (_train_unit(u, work), bar.update()))
            elif stage == "evaluate":
                for unit in todo:
                    _finish(unit, work, _run(unit, work))
                    bar.update()
            else:
                previous = json.loads((work / "timings.json").read_text())["last_run_wall_s"] if (work / "timings.json").exists() else {}
                for unit in todo:
                    t0 = time.perf_counter()
                    write_recipe_report(recipe, units, work, {**previous, **walls})
                    _finish(unit, work, time.perf_counter() - t0)
                    bar.update()
        walls[stage] = time.perf_counter() - start
    times = stage_times(units, work)
    print("time per stage (s of its units' work): " + ", ".join(f"{s} {times[s]['unit_s']:.0f}" for s in STAGES[:last + 1]))
    if until == "report":
        print(f"report: {work / 'REPORT.md'}")
    return units


def _command(args: argparse.Namespace) -> int:
    try:
        reproduce(load_recipe(args.recipe), Work(args.work), args.workers, args.rerun, args.until, args.dry_run)
    except (RecipeError, StageError) as e:
        raise SystemExit(f"lidarnav reproduce: error: {e}") from None
    return 0


def add_reproduce(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav reproduce` sub-command."""
    p = sub.add_parser("reproduce", help="run a recipe from nothing: simulate, prepare, train, evaluate, report",
                       description="Run every stage of a recipe (recipes/*.toml) in a work folder; a rerun skips "
                                   "what is done for the same settings and resumes what was interrupted.")
    p.add_argument("recipe", metavar="RECIPE", help="the recipe, a TOML file (recipes/cpu.toml)")
    p.add_argument("--work", required=True, metavar="DIR", help="work folder (created; resumed if it holds a run)")
    p.add_argument("--workers", type=int, default=1,
                   help="drives, trainings and episodes side by side (default %(default)s)")
    p.add_argument("--until", choices=STAGES, default="report", help="stop after this stage (default %(default)s)")
    p.add_argument("--rerun", choices=STAGES, default=None,
                   help="run this stage and those after it again although their settings did not change (after a code change)")
    p.add_argument("--dry-run", action="store_true", help="print what would run and why, and the commands; run nothing")
    p.set_defaults(func=_command)
