"""`lidarnav drive`, `lidarnav report` and `lidarnav demo`: closed-loop suites, their report, a short demo.

`drive_jobs` pairs every scenario with every controller (each checkpoint under each fusion mode,
and the expert reference when asked); `evaluate` runs the jobs, in worker processes if asked and
resumable through a journal, and returns one JSON-ready record per episode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing
import os
import re
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lidarnav.deploy.fusion import FUSION_MODES, WEIGHTED_MODES, check_window
from lidarnav.deploy.runtime import Runtime, stored_prepare
from lidarnav.eval import metrics
from lidarnav.eval.closed_loop import (Episode, ExpertReference, PolicyController, Shadow, Town, episode_metrics,
                                       run_episode)
from lidarnav.eval.recording import EpisodeRecorder
from lidarnav.eval.report import suite_tables, write_report
from lidarnav.eval.scenarios import SUITES, Scenario, failure_tag, seed_range, suite_scenarios
from lidarnav.data.osm import read_osm
from lidarnav.files import json_safe, write_json
from lidarnav.models.checkpoint import load_policy, resolve_checkpoint
from lidarnav.sim.faults import FAULT_KINDS, FaultConfig, OdometryFaultConfig
from lidarnav.sim.lidar import LidarConfig
from lidarnav.sim.splits import OSM_DIR_ENV, REAL_TOWNS, SPLITS, split_towns
from lidarnav.sim.sensors import GPS_SIGMA_M

FUSIONS = FUSION_MODES
PAPER_FUSIONS = ("none", "uniform", "evidential")  # the paper's three: what drive and demo compare unless told
JOURNAL_SUFFIX = ".partial.jsonl"
# what `lidarnav demo` drives unless told: a role of the shipped checkpoints' index
# (models.checkpoint.resolve_checkpoint; an installed copy of the package has none)
DEMO_CHECKPOINT = "lidar"


def episode_record(sc: Scenario, ep: Episode, fusion: str, shadow: bool = False, census: dict | None = None) -> dict:
    """One episode as JSON-ready data: what ran, its metrics, its outcome per suite, its trace.
    `census`: a recovery scenario's candidate starts (Scenario.planned); `shadow`: the policy
    rode beside the expert (closed_loop.Shadow)."""
    rec = {
        "suite": sc.suite, "scenario": sc.name, "town": sc.town, "seed": sc.seed,
        "controller": ep.controller, "fusion": fusion, "shadow": shadow,
        "failures": failure_tag(sc.loop.faults), "gps_sigma_m": sc.loop.gps_sigma,
        "metrics": episode_metrics(ep), "wall_s": ep.wall_s,
        "interventions": [list(map(float, iv)) for iv in ep.interventions],
        "trace": {k: np.round(getattr(ep, k), 6).tolist()
                  for k in ("t", "x", "y", "s", "distance", "curvature", "policy", "prediction", "variance", "fusion_age",
                           "offset", "heading_error")}
        | {"fault": [bool(f) for f in ep.fault],
           "predictions": [np.round(p, 6).tolist() for p in ep.predictions],
           "variances": [np.round(v, 9).tolist() for v in ep.variances]},
    }
    if sc.suite == "recovery":
        rec["direction"] = "ccw" if sc.rotation > 0 else "cw"
        rec["angle_deg"] = round(math.degrees(abs(sc.rotation)), 3)
        rec["recovery"] = {
            "success": metrics.recovery_success(ep.t, ep.offset, ep.heading_error, bool(ep.interventions)),
            "time_s": metrics.recovery_time(ep.t, ep.offset, ep.heading_error),
        }
        rec["start_census"] = census
    if sc.suite == "intersections":
        ok = metrics.junction_success([j[0] for j in ep.junctions], [iv[1] for iv in ep.interventions])
        since = [-math.inf] + [j[0] for j in ep.junctions[:-1]]
        until = [j[0] for j in ep.junctions[1:]] + [math.inf]

        def turn_in(command: np.ndarray, js: float, turn: float, before: float) -> float | None:
            """Metres before the node at which `command` turns in; None for a straight passage."""
            return None if metrics.maneuver_of(turn) == "straight" else metrics.turn_in(ep.s, command, js, turn, before)

        def turned_deg(command: np.ndarray, js: float, before: float, after: float) -> float:
            """The heading `command` turns through over the passage (deg, left +), which ends at
            the junctions before and after it."""
            reach = metrics.JUNCTION_REACH
            return math.degrees(metrics.turned(ep.s, command, max(js - reach, before), min(js + reach, after)))

        rec["junctions"] = [{"node": int(node), "maneuver": metrics.maneuver_of(turn), "success": bool(k),
                             "turn_in_m": turn_in(ep.curvature, js, turn, before),
                             "policy_turn_in_m": turn_in(ep.policy, js, turn, before),
                             "turned_deg": turned_deg(ep.curvature, js, before, after),
                             "policy_turned_deg": turned_deg(ep.policy, js, before, after)}
                            for (js, turn, node), k, before, after in zip(ep.junctions, ok, since, until)]
    return rec


@dataclass(frozen=True)
class Job:
    """One scenario driven by one controller: a checkpoint under a fusion mode, or the expert
    reference (checkpoint None)."""

    scenario: Scenario
    checkpoint: str | None
    fusion: str = "n/a"
    name: str | None = None  # the checkpoint's name in the tables (default: its file's stem)
    shadow: bool = False  # the policy rides beside the expert, who steers (closed_loop.Shadow)
    show_route: bool = True
    skip_repeated: bool = False  # Runtime's skip_repeated
    lead_s: float = 0.0  # Runtime's lead_s
    fusion_window_s: float | None = None  # Runtime's fusion_window_s
    timing_sigma: float = 0.0  # the expert's (ExpertReference)
    localise: bool | None = None  # Runtime's localise (None: as the checkpoint was trained)
    leg: int | None = None  # which of the scenario's legs (Scenario.plan) to drive; None: all

    def key(self, lidar: LidarConfig) -> str:
        """What identifies a finished job in a journal: the scenario with all its settings, the
        LiDAR, the controller and the checkpoint's bytes (a retrained file under the same name,
        or another --lane-m, is another job), and the leg."""
        settings = hashlib.sha1(repr((self.scenario, lidar)).encode()).hexdigest()[:12]
        leg = "" if self.leg is None else f" | leg {self.leg}"
        if self.checkpoint is None:
            timing = f" | timing {self.timing_sigma:g} m" if self.timing_sigma else ""
            return f"{self.scenario.name}@{settings} | expert{timing}{leg}"
        digest = hashlib.sha1(Path(self.checkpoint).read_bytes()).hexdigest()[:12]
        return (f"{self.scenario.name}@{settings} | {Path(self.checkpoint).name}@{digest} | {self.fusion}"
                f" | route={self.show_route}" + (" | skip_repeated" if self.skip_repeated else "")
                + (f" | lead {self.lead_s:g} s" if self.lead_s else "")
                + (f" | window {self.fusion_window_s:g} s" if self.fusion_window_s is not None else "")
                + ("" if self.localise is None else f" | localise={self.localise}")
                + (" | shadow" if self.shadow else "") + leg)


def checkpoint_names(paths: Sequence[str]) -> list[str]:
    """Each checkpoint's name in the tables: its file's stem, and where several files share a stem
    (runs/a/best.pt, runs/b/best.pt) as many of its folders as tell them apart (a/best, b/best)."""
    parts = [Path(p).with_suffix("").parts for p in paths]
    names = []
    for mine in parts:
        depth = 1
        while depth < len(mine) and sum(other[-depth:] == mine[-depth:] for other in parts) > parts.count(mine):
            depth += 1
        names.append("/".join(mine[-depth:]))
    return names


def drive_jobs(scenarios: Sequence[Scenario], checkpoints: Sequence[str], fusions: Sequence[str],
               expert: bool, without_route: bool = False, skip_repeated: bool = False,
               lead_s: float = 0.0, expert_timing: float = 0.0, localise: bool | None = None,
               fusion_window_s: float | None = None, shadow: bool = False) -> list[Job]:
    """Every scenario with each checkpoint x fusion (and the expert reference), scenario-major.

    checkpoints: files or roles of the checkpoint index (models.checkpoint.resolve_checkpoint),
    resolved here so that the tables name the file; without_route: also drive each map-taking
    checkpoint with the route left off its map;
    skip_repeated, lead_s, localise, fusion_window_s: the policies' runtimes' settings (Runtime); expert_timing: the
    expert's timing error (ExpertReference's timing_sigma); shadow: each policy rides beside the
    expert instead of steering (closed_loop.Shadow).
    """
    check_window(fusion_window_s)  # refused before any worker starts
    checkpoints = [str(resolve_checkpoint(ckpt)) for ckpt in checkpoints]
    controllers = []
    for ckpt, name in zip(checkpoints, checkpoint_names(checkpoints)):
        policy, _ = load_policy(ckpt)
        routes = (True, False) if without_route and policy.uses_map else (True,)
        for fusion in fusions:
            if fusion in WEIGHTED_MODES and getattr(policy.config, "head", "hybrid") != "hybrid":
                continue  # a deterministic head has no variance to weight by
            controllers += [dict(checkpoint=str(ckpt), name=name, fusion=fusion, show_route=show,
                                 skip_repeated=skip_repeated, lead_s=lead_s, localise=localise,
                                 fusion_window_s=fusion_window_s, shadow=shadow)
                            for show in routes]
    if expert:
        controllers.append(dict(checkpoint=None, timing_sigma=expert_timing))
    if not controllers:
        raise ValueError("nothing to drive: give --checkpoint and/or --expert")
    return [Job(sc, **c) for sc in scenarios for c in controllers]


class _Driver:
    """Runs jobs in one process, loading each town and checkpoint and planning each route once."""

    def __init__(self, folder: Path, lidar: LidarConfig, record: Path | None = None) -> None:
        self.folder, self.lidar, self.record = folder, lidar, record
        self.towns: dict[str, Town] = {}
        self.policies: dict[str, tuple] = {}
        self.plans: dict[tuple, tuple] = {}

    def controller(self, job: Job):
        if job.checkpoint is None:
            return ExpertReference(timing_sigma=job.timing_sigma)
        if job.checkpoint not in self.policies:
            policy, record = load_policy(job.checkpoint)
            self.policies[job.checkpoint] = policy, stored_prepare(record)
        policy, prepare = self.policies[job.checkpoint]
        label = (f"{job.name or Path(job.checkpoint).stem}{'' if job.show_route else ' (no route)'} / {job.fusion}"
                 f"{' (repeats skipped)' if job.skip_repeated else ''}{f' (lead {job.lead_s:g} s)' if job.lead_s else ''}"
                 f"{'' if job.fusion_window_s is None else f' (window {job.fusion_window_s:g} s)'}"
                 f"{'' if job.localise is None else (' (map by LiDAR)' if job.localise else ' (map by GPS)')}")
        runtime = Runtime(policy, job.fusion, prepare, show_route=job.show_route, skip_repeated=job.skip_repeated,
                          lead_s=job.lead_s, localise=job.localise, fusion_window_s=job.fusion_window_s)
        controller = PolicyController(runtime, label)
        return Shadow(ExpertReference(), controller) if job.shadow else controller

    def run(self, job: Job) -> list[dict]:
        sc = job.scenario
        if sc.town not in self.towns:
            self.towns[sc.town] = Town.load(sc.write_town(self.folder), self.lidar, seed=0)
        town = self.towns[sc.town]
        if sc.plan_key not in self.plans:  # once per worker: a trial's rotations and controllers share it
            self.plans[sc.plan_key] = sc.planned(town.network.graph())
        legs, census = self.plans[sc.plan_key]
        first = 0 if job.leg is None else job.leg
        records = []
        for leg, (path, start) in enumerate(legs[first:] if job.leg is None else legs[first:first + 1], first):
            controller = self.controller(job)
            observers = [] if self.record is None else [EpisodeRecorder(self.record / recording_name(sc, controller.label, leg, len(legs)))]
            records.append(episode_record(sc, run_episode(town, path, controller, sc.seed, sc.loop, start, sc.rotation,
                                                          sc.distance_m, sc.duration_s, observers), job.fusion, job.shadow, census))
        return records


def recording_name(sc: Scenario, controller: str, leg: int, legs: int) -> str:
    """The file of an episode's recording: its scenario, controller and (of a tour) leg, as a file name."""
    name = f"{sc.name}-{controller}" + (f"-leg{leg}" if legs > 1 else "")
    return re.sub(r"[^A-Za-z0-9.-]+", "_", name).strip("_") + ".rrd"


_worker: _Driver | None = None


def _start_worker(folder: Path, lidar: LidarConfig, threads: int, record: Path | None) -> None:
    global _worker
    torch.set_num_threads(threads)
    _worker = _Driver(folder, lidar, record)


def _run_in_worker(job: Job) -> list[dict]:
    return _worker.run(job)


def read_journal(path: Path) -> dict[str, list[dict]]:
    """Finished jobs of an interrupted run: key -> records. A line cut short by the interruption
    is ignored (its job runs again)."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[entry["key"]] = entry["records"]
    return done


def by_leg(jobs: Sequence[Job], graphs: dict) -> list[tuple[Job, float]]:
    """The jobs with a scenario of several legs (the junction tour) split into one job per leg,
    so that worker processes share a tour; each with the metres it plans to drive, to start the
    longest first. `graphs`: each scenario town's road graph (RoadNetwork.graph)."""
    plans, out = {}, []
    for job in jobs:
        sc = job.scenario
        if sc.plan_key not in plans:
            limit = sc.distance_m if sc.distance_m is not None else math.inf
            plans[sc.plan_key] = [min(path.length - start, limit) for path, start in sc.plan(graphs[sc.town])]
        metres = plans[sc.plan_key]
        out += ([(job, metres[0])] if len(metres) == 1 else
                [(replace(job, leg=i), m) for i, m in enumerate(metres)])
    return out


def evaluate(jobs: Sequence[Job], lidar: LidarConfig = LidarConfig(), progress: bool = True,
             workers: int = 1, journal: Path | None = None, record: Path | None = None) -> dict:
    """Run the jobs, `workers` processes side by side, longest first, a tour's legs as jobs of
    their own (by_leg); results (in job order, legs in order) and towns.

    Episodes are seeded, so the results do not depend on the number of workers. With `record`, a
    folder, each episode driven is also written there as a Rerun recording (EpisodeRecorder). With a journal,
    each finished job is appended to it as one JSON line, and jobs already there are not run again:
    an interrupted evaluation resumes where it stopped.
    """
    wall = time.perf_counter()
    done = read_journal(journal) if journal is not None else {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        networks = {}
        for sc in (job.scenario for job in jobs):
            if sc.town not in networks:
                networks[sc.town] = read_osm(sc.write_town(folder))
        towns = {name: [np.round(r.xy, 2).tolist() for r in net.roads] for name, net in networks.items()}  # for the report's maps
        planned = by_leg(jobs, {name: net.graph() for name, net in networks.items()})
        keys = [job.key(lidar) for job, _ in planned]
        todo = sorted(((key, job, metres) for key, (job, metres) in zip(keys, planned) if key not in done),
                      key=lambda item: -item[2])
        bar = tqdm(total=len(planned), initial=len(planned) - len(todo), desc="drive", unit="run", disable=not progress)

        def finish(key: str, records: list[dict]) -> None:
            done[key] = records = json_safe(records)  # as a resumed run reads them back
            if journal is not None:
                with open(journal, "a") as f:
                    f.write(json.dumps({"key": key, "records": records}) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
            bar.update()

        with bar:
            if workers <= 1 or len(todo) <= 1:
                driver = _Driver(folder, lidar, record)
                for key, job, _ in todo:
                    finish(key, driver.run(job))
            else:
                threads = max(1, (os.cpu_count() or 1) // workers)
                with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_start_worker, initargs=(folder, lidar, threads, record)) as pool:
                    running = {pool.submit(_run_in_worker, job): key for key, job, _ in todo}
                    for future in as_completed(running):
                        finish(running[future], future.result())
    results = [record for key in keys for record in done[key]]
    wall = time.perf_counter() - wall
    driven = sum(r["metrics"]["duration_s"] for key, *_ in todo for r in done[key])
    return {"results": results, "towns": towns, "lidar_azimuth_steps": lidar.azimuth_steps,
            "throughput": {"simulated_s": driven, "wall_s": wall, "workers": workers,
                           "realtime_factor": driven / wall if wall > 0 else math.nan}}


def throughput_line(data: dict) -> str:
    t = data["throughput"]
    return (f"simulated {t['simulated_s']:.0f} s in {t['wall_s']:.0f} s of wall time with {t['workers']} "
            f"worker(s): {t['realtime_factor']:.2f}x real time")


def _seeds(text: str) -> int | range:
    """`--seeds`: a count N, or A-B for the seeds A to B (more seeds of an evaluation already run)."""
    first, dash, last = text.partition("-")
    try:
        seeds = range(int(first), int(last) + 1) if dash else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds are N or A-B, not {text!r}") from None
    if len(seed_range(seeds)) == 0:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    return seeds


def drive_towns(towns: Sequence[str], split: str | None) -> list[str] | None:
    """The towns `lidarnav drive` drives: those named, then the split's (None: the suites' defaults)."""
    named = list(towns) + (list(split_towns(split)) if split else [])
    return list(dict.fromkeys(named)) or None


def _drive(args: argparse.Namespace) -> int:
    try:
        return _drive_towns(args)
    except (ValueError, FileNotFoundError) as e:  # a town that cannot hold a suite, a missing file
        raise SystemExit(f"lidarnav drive: error: {e}") from None


def held_scenarios(scenarios: Sequence[Scenario], strict: bool) -> tuple[list[Scenario], list[str]]:
    """The scenarios whose town can hold their suite (Scenario.plan), and why each other cannot.
    `strict`: raise the first refusal's ValueError instead (a town the user named)."""
    kept, refused, graphs, refusals = [], [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for sc in scenarios:
            if sc.town not in graphs:
                graphs[sc.town] = read_osm(sc.write_town(Path(tmp))).graph()
            if sc.plan_key not in refusals:  # a recovery start's rotations share one plan
                try:
                    sc.plan(graphs[sc.town])
                    refusals[sc.plan_key] = None
                except ValueError as e:
                    if strict:
                        raise
                    refusals[sc.plan_key] = e
            if refusals[sc.plan_key] is None:
                kept.append(sc)
            else:
                refused.append(f"{sc.name}: {refusals[sc.plan_key]}")
    return kept, refused


def _drive_towns(args: argparse.Namespace) -> int:
    towns = drive_towns(args.town, args.split)
    scenarios = [s for f in args.failures
                 for s in suite_scenarios(args.suite, args.seeds,
                                          FaultConfig(tuple(args.failure_kinds), frames=args.failure_frames)
                                          if f == "every50m" else None,
                                          args.lane_m, towns)]
    seen, unique = set(), []
    for s in scenarios:  # recovery ignores the failure setting: run it once
        if s.name not in seen:
            seen.add(s.name)
            unique.append(replace(s, loop=replace(s.loop, gps_sigma=args.gps_sigma,
                                                  odometry_faults=OdometryFaultConfig() if args.odometry_faults else None)))
    # a town named is refused for a suite it cannot hold; a split's town is left out of it, said so
    unique, left_out = held_scenarios(unique, strict=not args.split)
    for line in left_out:
        print(f"left out: {line}")
    jobs = drive_jobs(unique, args.checkpoint, args.fusion, args.expert or args.expert_timing_error > 0,
                      args.without_route, args.skip_repeated_scans, args.lead_s, args.expert_timing_error,
                      {"trained": None, "gps": False, "lidar": True}[args.map_position], args.fusion_window,
                      args.shadow)
    journal = Path(str(args.json) + JOURNAL_SUFFIX) if args.json else None
    data = evaluate(jobs, LidarConfig(azimuth_steps=args.azimuth_steps), workers=args.workers, journal=journal,
                    record=Path(args.record) if args.record else None)
    data["left_out"] = left_out
    if args.json:
        write_json(Path(args.json), json_safe(data), indent=None)
        journal.unlink(missing_ok=True)
    if args.report:
        print(f"report: {write_report(data, args.report)}")
    print(suite_tables(data["results"]))
    print(throughput_line(data))
    return 0


def _report(args: argparse.Namespace) -> int:
    data = json.loads(Path(args.results).read_text())
    print(f"report: {write_report(data, args.out)}")
    return 0


# The demo's failure: a blackout of 1 s (no returns, the plainest sensor failure and the one the
# fusion is for; `lidarnav drive --failure-kinds` gives the others and their mix).
DEMO_FAILURES = FaultConfig(kinds=("blackout",), frames=10)


def _demo(args: argparse.Namespace) -> int:
    try:
        ckpt = resolve_checkpoint(args.checkpoint)
        checkpoints, note = [str(ckpt)], f"Checkpoint: {ckpt.name}."
    except FileNotFoundError as e:
        checkpoints = []
        note = (f"NO CHECKPOINT ({e}): only the expert reference (true pose, not a learned model) "
                f"drives; train one (`lidarnav train`) or pass --checkpoint.")
        print(note)
    scenarios = list(suite_scenarios("lane", 1, DEMO_FAILURES, args.lane_m))
    data = evaluate(drive_jobs(scenarios, checkpoints, PAPER_FUSIONS, expert=True), workers=args.workers)
    data["note"] = note + (f" Lane-stable, {args.lane_m:g} m on dev town 0, a LiDAR blackout (no returns) of "
                           f"{DEMO_FAILURES.frames} frames every {DEMO_FAILURES.every_m:g} m.")
    print(suite_tables(data["results"]))
    print(throughput_line(data))
    write_json(Path(args.out) / "results.json", json_safe(data), indent=None)
    print(f"report: {write_report(data, args.out)}")
    return 0


def add_drive(sub: argparse._SubParsersAction) -> None:
    """`lidarnav drive`: the closed-loop suites."""
    p = sub.add_parser("drive", help="closed-loop evaluation suites in the simulator")
    p.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="policy checkpoint: a file or a role of checkpoints/index.json (nav, lidar, recovery, ...; "
                        "repeat for several models)")
    p.add_argument("--expert", action=argparse.BooleanOptionalAction, default=True,
                   help="the expert reference row beside the policies (true pose, not learned; it casts no LiDAR, "
                        "so it costs little; default on, --no-expert leaves it out)")
    p.add_argument("--expert-timing-error", type=float, default=0.0, metavar="M",
                   help="the expert row steers from a pose placed M m early or late along the road (a slowly "
                        "wandering error): how precisely turns must be placed (implies --expert)")
    p.add_argument("--without-route", action="store_true",
                   help="also drive each navigation (map) checkpoint with no route on its map")
    p.add_argument("--shadow", action="store_true",
                   help="the expert steers and each checkpoint rides beside it on the same sensors, its commands "
                        "recorded: the intersection suite then lists where each policy turns into a corner "
                        "against the expert")
    p.add_argument("--skip-repeated-scans", action="store_true",
                   help="give a scan identical to the previous one (a stalled driver) no weight in evidential "
                        "fusion (not the paper's)")
    p.add_argument("--lead-s", type=float, default=0.0, metavar="S",
                   help="command the control predicted for where the car will be S seconds on, the steering's "
                        "delay (not the paper's; default %(default)s)")
    p.add_argument("--fusion-window", type=float, default=None, metavar="S",
                   help="fuse only the predictions made in the last S seconds (not the paper's; default: all K "
                        "lookaheads, whose span in time grows as the car slows)")
    p.add_argument("--map-position", choices=("trained", "gps", "lidar"), default="trained",
                   help="draw the route map at the GPS fix or the LiDAR-localised position (default: as the "
                        "checkpoint's cache drew it)")
    p.add_argument("--suite", choices=SUITES + ("all",), default="lane")
    p.add_argument("--town", action="append", default=[], metavar="TOWN",
                   help="drive this town (repeat for several): an OSM file (.osm, .osm.gz, .osm.bz2, .osm.pbf), "
                        f"a procedural town (train-<i>, dev-<i>, test-<i>, track) or a real extract "
                        f"({', '.join(REAL_TOWNS)}, looked for in ${OSM_DIR_ENV} or ../shared/data/osm); "
                        "default: dev-0..2 (track for intersections), seed i on town i %% 3")
    p.add_argument("--split", choices=tuple(SPLITS), default=None,
                   help="drive every town of the split: dev (where models and settings are chosen) or test "
                        "(held out, only reported): " + "; ".join(f"{k}: {' '.join(v)}" for k, v in SPLITS.items()))
    p.add_argument("--fusion", nargs="+", choices=FUSIONS, default=list(PAPER_FUSIONS),
                   help="fusion modes to drive each checkpoint with (deploy.fusion: evidential is the paper's "
                        "Algorithm 1, evidential-aged adds a process noise per metre of age; default: %(default)s)")
    p.add_argument("--failures", nargs="+", choices=("every50m", "none"), default=["every50m"])
    p.add_argument("--failure-frames", type=int, default=FaultConfig.frames, metavar="N",
                   help="frames each LiDAR failure lasts (default %(default)s)")
    p.add_argument("--failure-kinds", nargs="+", choices=FAULT_KINDS, default=list(FAULT_KINDS), metavar="KIND",
                   help=f"the failures drawn from ({', '.join(FAULT_KINDS)}; default all)")
    p.add_argument("--odometry-faults", action="store_true",
                   help=f"also fail the odometry every {OdometryFaultConfig.every_m:g} m, half-way between the LiDAR "
                        f"failures, for {OdometryFaultConfig.frames} frames: a dropped wheel speed, a time stamp "
                        f"{OdometryFaultConfig.clock_step_s:g} s early or a speed {OdometryFaultConfig.spike_factor:g} "
                        "times too high")
    p.add_argument("--seeds", type=_seeds, default=3, metavar="N|A-B",
                   help="seeds per scenario: N for seeds 0 to N-1, A-B for seeds A to B (default %(default)s)")
    p.add_argument("--gps-sigma", type=float, default=GPS_SIGMA_M, metavar="M",
                   help="the GPS fixes' slowly wandering error, m per axis (default %(default)s)")
    p.add_argument("--lane-m", type=float, default=500.0, help="metres per lane-stable run (default %(default)s)")
    p.add_argument("--azimuth-steps", type=int, default=LidarConfig.azimuth_steps,
                   help="LiDAR azimuth steps; keep the training drives' value (default %(default)s)")
    p.add_argument("--workers", type=int, default=1,
                   help="episodes driven side by side in worker processes (default %(default)s)")
    p.add_argument("--json", metavar="PATH",
                   help=f"write all results here; finished runs are kept in PATH{JOURNAL_SUFFIX} "
                        "until then, and a rerun with the same PATH resumes from them")
    p.add_argument("--report", metavar="DIR", help="also write the report folder")
    p.add_argument("--record", metavar="DIR",
                   help="also write each episode driven as a Rerun recording, DIR/<scenario>-<controller>.rrd "
                        "(scans, route maps, every lookahead; `rerun FILE.rrd` shows it)")
    p.set_defaults(func=_drive)


def add_report(sub: argparse._SubParsersAction) -> None:
    """`lidarnav report`: markdown and plots from `lidarnav drive --json` results."""
    p = sub.add_parser("report", help="markdown tables and plots from drive results")
    p.add_argument("results", metavar="JSON", help="results of lidarnav drive --json")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_report)


def add_demo(sub: argparse._SubParsersAction) -> None:
    """`lidarnav demo`: the reduced suite with the shipped checkpoint."""
    p = sub.add_parser("demo", help="lane-stable with LiDAR failures, three fusions, on a built-in dev town (dev-0)")
    p.add_argument("--checkpoint", default=DEMO_CHECKPOINT, metavar="CKPT",
                   help="policy checkpoint: a file or a role of checkpoints/index.json (default %(default)s, the "
                        "shipped lane keeper)")
    p.add_argument("--lane-m", type=float, default=300.0, help="metres per run (default %(default)s)")
    p.add_argument("--out", default="demo-report", metavar="DIR", help="report folder (default %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="runs side by side in worker processes (default %(default)s)")
    p.set_defaults(func=_demo)
