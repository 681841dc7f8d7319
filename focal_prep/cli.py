"""Command line: ``focal-prep run | status | unlock | plan | verify | audit | inspect | review |
eval | manifest | export | convert | demo``.

Heavy imports (lerobot, torch, rerun) happen inside the commands that need them, so that
``focal-prep --help`` answers at once.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .errors import FocalPrepError


class _ContextFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.stage = getattr(record, "stage", "-")
        record.episode = getattr(record, "episode", "-")
        return True


def _setup_logging(verbose: int, quiet: bool = False) -> None:
    h = logging.StreamHandler()
    h.addFilter(_ContextFilter())
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s [%(stage)s ep=%(episode)s] %(message)s", "%H:%M:%S"))
    root = logging.getLogger("focal_prep")
    root.handlers[:] = [h]
    root.propagate = False  # lerobot's import calls logging.debug(), which gives the root logger a handler: no second copy
    root.setLevel(logging.ERROR if quiet else logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    # quiet third parties (issue 19): lerobot's torchcodec warning only with -v
    from .third_party_output import TORCHCODEC_LOGGER, DropTorchcodecWarning

    tc = logging.getLogger(TORCHCODEC_LOGGER)
    tc.filters[:] = [f for f in tc.filters if not isinstance(f, DropTorchcodecWarning)]
    if not verbose:
        tc.addFilter(DropTorchcodecWarning())


def parse_episodes(text: str | None) -> list[int] | None:
    """'0,2-4' -> [0, 2, 3, 4]. Malformed or empty selections are a ConfigError."""
    from .errors import ConfigError

    if text is None:
        return None
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ConfigError(f"--episodes: range {part!r} is empty (its end is before its start)")
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ConfigError(f"--episodes: {part!r} is not an episode index or a range like 2-5") from None
    if not out:
        raise ConfigError(f"--episodes {text!r} selects no episode")
    return sorted(set(out))


def cmd_run(args: argparse.Namespace) -> int:
    from .atomic import write_json_atomic
    from .config import load_run_config
    from .engine import build_plan, run_plan
    from .engine.executors import make_executor

    if args.workers < 1:
        from .errors import ConfigError

        raise ConfigError(f"--workers must be at least 1 (got {args.workers})")
    cfg = load_run_config(args.config)
    plan = build_plan(cfg, stage=args.stage, until=args.until, episodes=parse_episodes(args.episodes), force=args.force)
    if args.dry_run:
        print(plan.describe())
        return 0
    executor = make_executor(args.workers)
    if (args.executor or cfg.executor.kind) == "ray":  # a Ray cluster (README: Running on a Ray cluster)
        from .engine.ray_executor import RayExecutor

        executor = RayExecutor.from_config(cfg.executor, pool_size=args.workers if args.workers > 1 else None)
    try:
        report = run_plan(plan, executor, progress=not (args.quiet or args.quiet_logs))
    except KeyboardInterrupt:
        print("interrupted: finished units are kept; run the same command again to finish the rest", file=sys.stderr)
        return 130
    finally:
        getattr(executor, "close", lambda: None)()
    write_json_atomic(cfg.path(cfg.output_root) / "reports" / "last_run.json", report.to_json())
    print(f"focal-prep run {args.config}:")
    print(report.describe(debug=getattr(args, "debug", False)))
    if cfg.stages.release is not None and "release" in plan.selected and report.ok:
        print(f"release: {cfg.path(cfg.output_root) / 'releases' / cfg.stages.release.name / cfg.stages.release.version}")
    return 0 if report.ok else 1


def cmd_status(args: argparse.Namespace) -> int:
    from .config import load_run_config
    from .engine import build_plan

    cfg = load_run_config(args.config)
    plan = build_plan(cfg)
    print(f"{cfg.source_path}: {len(plan.episodes)} episodes, output {cfg.path(cfg.output_root)}")
    for name in plan.selected:
        c = plan.counts(name)
        total = len(plan.units[name])
        done = c.get("cached", 0) + c.get("excluded", 0)
        extra = ", ".join(f"{v} {k}" for k, v in sorted(c.items()) if k != "cached")
        print(f"  {name:9s} {done}/{total} done" + (f" ({extra})" if extra else ""))
    _print_leases(plan.store)
    return 0


def _print_leases(store) -> None:
    """The runs holding this output root and what they claim (``focal-prep status``)."""
    leases, claims = store.leases(), store.claims()
    if not leases and not claims:
        print("  no run holds this output root")
        return
    per_run: dict[str, list] = {}
    for c in claims:
        per_run.setdefault(c.holder.run_id if c.holder else "?", []).append(c)
    for ls in leases:
        who = ls.holder.describe() if ls.holder else f"lease file {ls.path}"
        n = len(per_run.pop(ls.run_id, []))
        print(f"  lease {ls.run_id}: {who}: {'ALIVE' if ls.alive else 'dead'} ({ls.why}); {n} claim(s)")
    for run_id, cs in sorted(per_run.items()):
        for c in cs:
            print(f"  claim {c.describe()}")


def cmd_unlock(args: argparse.Namespace) -> int:
    """Break leases and claims by hand (a run on a host that will never come back, when its
    TTL is too long to wait for). A live run's are refused unless --force."""
    from .config import load_run_config
    from .engine.store import UnitStore
    from .errors import ConfigError

    cfg = load_run_config(args.config)
    store = UnitStore(cfg.path(cfg.output_root))
    if not args.all and not args.run:
        _print_leases(store)
        print("name the run to unlock with --run RUN_ID, or --all")
        return 0
    leases = [ls for ls in store.leases() if args.all or ls.run_id == args.run]
    claims = [c for c in store.claims() if args.all or (c.holder is not None and c.holder.run_id == args.run)]
    if args.run and not leases and not claims:
        raise ConfigError(f"--run {args.run}: no lease or claim of that run in {store.root}")
    live = [x for x in [*leases, *claims] if x.alive]
    if live and not args.force:
        raise ConfigError(f"{len(live)} of these are held by a live run ({live[0].why}); stop that run first, or pass --force")
    for ls in leases:
        store.break_lease(ls.run_id)
        print(f"broke lease {ls.run_id} ({ls.why})")
    for c in claims:
        store.break_claim(c.key)
        print(f"broke claim {c.describe()}")
    return 0


def read_release_manifest(path: str | Path) -> Path:
    """The release folder a command names (its folder or its manifest.json), checked to hold a
    readable manifest: a wrong path or a broken manifest is named here, not deep inside a reader."""
    from .errors import DataError

    p = Path(path)
    root = p.parent if p.name == "manifest.json" else p
    man = root / "manifest.json"
    if not root.is_dir():
        raise DataError("no such release folder", file=str(root))
    if not man.is_file():
        raise DataError("not a release: it has no manifest.json", file=str(man))
    try:
        data = json.loads(man.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"the release manifest is not valid JSON: {e}", file=str(man)) from None
    if not isinstance(data, dict):
        raise DataError(f"the release manifest must be a JSON object, not {type(data).__name__}", file=str(man))
    return root


def cmd_verify(args: argparse.Namespace) -> int:
    from .release.verify import verify_release

    report = verify_release(read_release_manifest(args.release), config=args.config)
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print(report.describe())
    return 0 if report.ok else 1


def cmd_audit(args: argparse.Namespace) -> int:
    from .errors import ConfigError
    from .release.audit import audit_release

    if args.rows is not None and args.rows < 1:
        raise ConfigError(f"--rows must be at least 1 (got {args.rows})")
    if args.rtol is not None and not args.rtol >= 0:
        raise ConfigError(f"--rtol must be a tolerance >= 0 (got {args.rtol})")
    report = audit_release(read_release_manifest(args.release), Path(args.config), rows=args.rows, rtol=args.rtol)
    print(json.dumps(report, indent=2) if args.json else report["text"])
    return 0 if report["ok"] else 1


def cmd_inspect(args: argparse.Namespace) -> int:
    from .inspect import inspect_command

    return inspect_command(args)


def cmd_convert(args: argparse.Namespace) -> int:
    from .config import load_mcap_config
    from .convert.mcap import convert_mcap

    cfg = load_mcap_config(args.config)
    res = convert_mcap(cfg, show_third_party=args.verbose > 0)
    quiet = getattr(args, "quiet_logs", False)
    for r in res["recordings"]:
        if r["status"] == "ok" and not quiet:
            a, rep = r["report"]["alignment"], r["report"]
            extra = f", truncated: {rep['truncated']}" if rep.get("truncated") else ""
            skew = rep.get("camera_skew", {}).get("flagged_frames", [])
            extra += f", {len(skew)} frames with camera skew > {rep['camera_skew']['max_camera_skew_s']}s" if skew else ""
            print(f"  {r['file']}: {a['kept']} frames ({a['dropped']} dropped, {a['duplicated']} duplicated, "
                  f"{rep['out_of_order_messages']} messages out of log-time order{extra})")
        elif r["status"] != "ok":
            print(f"  FLAGGED {r['file']}: {r['reason']}", file=sys.stderr if quiet else sys.stdout)
    state = "written" if res["written"] else "unchanged"
    print(f"{cfg.path(cfg.output)}: {res['episodes']} episodes ({state}; {res['converted']} recordings converted, {res['reused']} reused)")
    return 0 if all(r["status"] == "ok" for r in res["recordings"]) else 1


def cmd_review(args: argparse.Namespace) -> int:
    from .annotators.review_cli import review_command

    return review_command(args)


def cmd_eval(args: argparse.Namespace) -> int:
    from .eval import commands

    return commands.annotations_command(args) if args.eval_command == "annotations" else commands.masks_command(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from .errors import ConfigError

    if args.size < 32:  # smaller frames crash the AV1 encoder in a worker process
        raise ConfigError(f"--size must be at least 32 pixels (got {args.size})")
    if args.episodes_per_task < 1:
        raise ConfigError(f"--episodes-per-task must be at least 1 (got {args.episodes_per_task}); an empty demo is of no use")
    if args.max_frames is not None and args.max_frames < 2:
        raise ConfigError(f"--max-frames must be at least 2 (got {args.max_frames})")
    if args.kind == "robosuite":
        from .demo.robosuite_demo import make_robosuite_demo

        res = make_robosuite_demo(Path(args.out), episodes_per_task=args.episodes_per_task, size=args.size, seed=args.seed, max_frames=args.max_frames)
        secs = res["seconds_per_episode"]
        print(f"wrote {args.out}: {len(secs)} episodes, frames {res['frames']}, {sum(secs) / len(secs):.1f} s per episode")
        return 0
    if args.kind == "scenes":
        from .demo.replay_scenes import make_scenes_demo

        cfg = make_scenes_demo(Path(args.out), episodes_per_task=args.episodes_per_task, size=args.size, seed=args.seed,
                               frames=args.max_frames or 20, write_config=not args.data_only)
        print(f"wrote {args.out} (run config {cfg})")
        return 0
    from .demo.synthetic import make_synthetic_demo

    out = make_synthetic_demo(Path(args.out), episodes_per_task=args.episodes_per_task, size=args.size, seed=args.seed, write_config=not args.data_only)
    print(f"wrote {out}")
    return 0


def cmd_manifest(args: argparse.Namespace) -> int:
    from .taskgen.commands import manifest_command

    return manifest_command(args)

def cmd_export(args: argparse.Namespace) -> int:
    from .export.lerobot_language import export_lerobot

    res = export_lerobot(read_release_manifest(args.release), Path(args.dataset), Path(args.out), extras=not args.no_extras)
    print(f"wrote {res['path']}: {res['episodes']} episodes, {res['subtask_rows']} subtask rows in {res['column']}"
          + (f", extra features {', '.join(res['extras'])}" if res["extras"] else "") + f" (LeRobot validator: {res['validator']})")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from .config import load_run_config
    from .costplan import describe, plan_cost, to_json

    from .errors import ConfigError

    for flag, v in (("--geometry-s-per-frame", args.geometry_s_per_frame), ("--motion-s-per-clip", args.motion_s_per_clip)):
        if v is not None and not v > 0:
            raise ConfigError(f"{flag} must be a positive number of seconds (got {v})")
    if args.calibrate < 0:
        raise ConfigError(f"--calibrate must be 0 (no timing) or a number of units (got {args.calibrate})")
    cfg = load_run_config(args.config)
    plan = plan_cost(cfg, geometry_s=args.geometry_s_per_frame, motion_s=args.motion_s_per_clip, calibrate_units=args.calibrate)
    print(to_json(plan) if args.json else describe(plan))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="focal-prep", description="Offline FOCAL-VLA distillation targets for LeRobot datasets.")
    p.add_argument("-v", "--verbose", action="count", default=0, help="-v: progress logs and third-party output, -vv: debug")
    p.add_argument("-q", "--quiet", dest="quiet_logs", action="store_true", help="only errors and the final summary")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks for errors (for bug reports)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the stage DAG for one run config")
    r.add_argument("config", help="run config YAML (see manifests/)")
    r.add_argument("--stage", help="run only this stage (missing upstream units run first)")
    r.add_argument("--until", help="run every stage up to and including this one")
    r.add_argument("--episodes", help="episode indices, e.g. '0,2-4' (dataset-level stages are skipped)")
    r.add_argument("--force", action="store_true", help="recompute the selected stages even where cached")
    r.add_argument("--dry-run", action="store_true", help="print the plan: cached units, units to run and why")
    r.add_argument("--workers", type=int, default=1, help="local worker processes (default 1: in-process); with Ray: the actor pool size")
    r.add_argument("--executor", choices=["local", "ray"], help="where units run (default: the config's executor.kind, else local)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("status", help="progress per stage, and the runs holding the output root (leases, claims)")
    s.add_argument("config")
    s.set_defaults(func=cmd_status)

    ul = sub.add_parser("unlock", help="break the leases and claims of a run that will not come back")
    ul.add_argument("config")
    ul.add_argument("--run", help="the run id (focal-prep status lists them)")
    ul.add_argument("--all", action="store_true", help="every lease and claim of this output root")
    ul.add_argument("--force", action="store_true", help="also when the holder looks alive")
    ul.set_defaults(func=cmd_unlock)

    v = sub.add_parser("verify", help="check a release: schema, hashes, shapes, rows, validity, statistics")
    v.add_argument("release", help="release folder or its manifest.json")
    v.add_argument("--config", help="run config to check the fingerprints against")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_verify)

    a = sub.add_parser("audit", help="re-run the teacher on the audited rows and compare with the cached sums and the release")
    a.add_argument("release")
    a.add_argument("config")
    a.add_argument("--rows", type=int, default=None, help="at most this many audited rows")
    a.add_argument("--rtol", type=float, default=None, help="teacher tolerance (default from the teacher's compute dtype: float32 1e-5, float16 5e-3, bfloat16 2e-2)")
    a.add_argument("--json", action="store_true")
    a.set_defaults(func=cmd_audit)

    i = sub.add_parser("inspect", help="write a Rerun recording of episodes of a release or a run in progress")
    i.add_argument("target", help="release folder (or manifest.json), or a run config")
    i.add_argument("--episode", type=int, action="append", required=True, help="episode index (repeat for several)")
    i.add_argument("--scope", default="subtask", choices=["subtask", "task", "full"])
    i.add_argument("--config", help="run config, when the target is a release and images are needed")
    i.add_argument("--ground-truth", help="a manual annotation file (the demos' ground_truth.json) to show beside the annotator's boundaries")
    g = i.add_mutually_exclusive_group()
    g.add_argument("--save", help="write an .rrd file")
    g.add_argument("--spawn", action="store_true", help="open a local viewer")
    g.add_argument("--serve", action="store_true", help="serve to a web viewer")
    i.set_defaults(func=cmd_inspect)

    c = sub.add_parser("convert", help="convert recordings to a LeRobot v3.0 dataset")
    c.add_argument("kind", choices=["mcap", "rosbag"], help="recording format (both read .mcap, ROS 1 .bag and rosbag2 folders)")
    c.add_argument("config", help="conversion config YAML (README: Real-world recordings)")
    c.set_defaults(func=cmd_convert)

    rv = sub.add_parser("review", help="list flagged/unreviewed annotations; accept, reject or edit one; contact sheets; QA")
    rv.add_argument("config")
    rv.add_argument("--episode", type=int, help="show (or decide) this episode")
    rv.add_argument("--all", action="store_true", help="list every episode, not only flagged/unreviewed ones")
    dec = rv.add_mutually_exclusive_group()
    dec.add_argument("--accept", action="store_true")
    dec.add_argument("--reject", action="store_true")
    dec.add_argument("--edit-starts", help="new start frames, e.g. '0,24,59,83'")
    rv.add_argument("--edit-entities", help="with --edit-starts: entities per subtask, e.g. 'red_cube;red_cube,green_cube'")
    rv.add_argument("--note", help="reviewer's note stored with the decision")
    rv.add_argument("--sheets", action="store_true", help="write a contact-sheet PNG per episode with its boundaries (<output_root>/review/)")
    rv.add_argument("--qa", action="store_true", help="boundary error against --ground-truth, else against gripper events")
    rv.add_argument("--ground-truth", help="manual annotation file to compare with (the demos: demo/<name>/ground_truth.json)")
    rv.add_argument("--tolerance", type=int, default=3, help="QA: frames counted as agreeing")
    rv.add_argument("--json", action="store_true")
    rv.add_argument("--serve", action="store_true", help="serve the review page (episode list, episode pages, decisions) on --host:--port")
    rv.add_argument("--host", default="127.0.0.1", help="--serve: address to listen on (default loopback; any other needs --token)")
    rv.add_argument("--port", type=int, default=8765, help="--serve: port (default 8765; 0: any free port)")
    rv.add_argument("--token", help="--serve: every request must carry this token (or set $FOCAL_PREP_REVIEW_TOKEN)")
    rv.set_defaults(func=cmd_review)

    ev = sub.add_parser("eval", help="how right are the labels: annotations against ground truth or another run, masks against reference masks")
    esub = ev.add_subparsers(dest="eval_command", required=True)
    ea = esub.add_parser("annotations", help="subtask boundaries and texts of a run's annotate cache against ground truth (--ground-truth) or another run (--against)")
    ea.add_argument("config")
    src = ea.add_mutually_exclusive_group(required=True)
    src.add_argument("--ground-truth", help="manual annotation file (docs/annotations.md), e.g. demo/robosuite/ground_truth.json")
    src.add_argument("--against", metavar="CONFIG2", help="another run config whose annotate cache is the reference")
    em = esub.add_parser("masks", help="entity masks of a run's masks cache against another run's (--reference)")
    em.add_argument("config")
    em.add_argument("--reference", required=True, metavar="CONFIG2", help="run config whose masks cache is the reference (e.g. simulator masks)")
    em.add_argument("--min-iou", type=float, default=0.5, help="IoU from which a track covers a reference entity (identity)")
    em.add_argument("--bad-iou", type=float, default=0.5, help="a track with a lower mean IoU is bad (scores the QA flags)")
    for e in (ea, em):
        e.add_argument("--episodes", help="episode indices, e.g. '0,2-4'")
        e.add_argument("--json", action="store_true", help="the full result as JSON")
        e.add_argument("--report", metavar="DIR", help="write an offline HTML report (PNG plots, needs the report extra) into DIR")
    ev.set_defaults(func=cmd_eval)

    d = sub.add_parser("demo", help="generate a demo dataset: robosuite (simulator, needs the sim extra), scenes (plain MuJoCo, two scenes "
                       "with raw states for the replay source, needs the replay extra) or synthetic (drawn, for tests)")
    d.add_argument("out")
    d.add_argument("--kind", choices=["robosuite", "scenes", "synthetic"], default="robosuite")
    d.add_argument("--max-frames", type=int, default=None, help="robosuite: stop recording an episode after this many frames")
    d.add_argument("--episodes-per-task", type=int, default=2)
    d.add_argument("--size", type=int, default=128)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--data-only", action="store_true", help="synthetic: no run.yaml/tasks.yaml (the shipped instance keeps them in manifests/demo)")
    d.set_defaults(func=cmd_demo)

    # task manifests (focal_prep/taskgen): from LIBERO BDDL, check against a dataset, instantiate templates
    man = sub.add_parser("manifest", help="task manifests: generate from LIBERO BDDL, check against a dataset, instantiate templates")
    msub = man.add_subparsers(dest="manifest_command", required=True)
    man_bddl = msub.add_parser("from-bddl", help="LIBERO BDDL files (or folders of them) -> a task manifest")
    man_bddl.add_argument("inputs", nargs="+", help="BDDL files or folders (e.g. libero/libero/bddl_files/libero_goal)")
    man_bddl.add_argument("-o", "--output", required=True, help="manifest YAML to write")
    man_bddl.add_argument(
        "--task-text",
        choices=["filename", "language"],
        default="filename",
        help="filename: the text LIBERO's datasets store (from the file name; default); language: the (:language ...) line",
    )
    man_check = msub.add_parser("check", help="validate a manifest; with --dataset, list dataset task texts without an entry")
    man_check.add_argument("manifest")
    man_check.add_argument("--dataset", help="LeRobot dataset root (v3.0, v2.1, v2.0)")
    man_inst = msub.add_parser("instantiate", help="a concrete manifest for a dataset's task texts from a manifest with templates")
    man_inst.add_argument("manifest")
    man_inst.add_argument("--dataset", required=True)
    man_inst.add_argument("-o", "--output", required=True)
    man.set_defaults(func=cmd_manifest)

    x = sub.add_parser("export", help="export a release into another format: lerobot (a v3.0 copy with subtask language rows)")
    x.add_argument("kind", choices=["lerobot"])
    x.add_argument("release", help="release folder or its manifest.json")
    x.add_argument("--dataset", required=True, help="the release's source LeRobot v3.0 dataset (read only)")
    x.add_argument("--out", required=True, help="new dataset folder to write (must not exist)")
    x.add_argument("--no-extras", action="store_true", help="only the language columns: no validity or fingerprint features")
    x.set_defaults(func=cmd_export)

    pl = sub.add_parser("plan", help="what a run will cost (frames, teacher calls, GPU-hours, bytes, VLM requests), from metadata only")
    pl.add_argument("config")
    pl.add_argument("--json", action="store_true")
    pl.add_argument("--geometry-s-per-frame", type=float, help="override the geometry teacher's seconds per frame")
    pl.add_argument("--motion-s-per-clip", type=float, help="override the motion teacher's seconds per clip")
    pl.add_argument("--calibrate", type=int, default=0, metavar="N", help="time N units of each configured teacher on this machine")
    pl.set_defaults(func=cmd_plan)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose, args.quiet_logs)
    try:
        return args.func(args)
    except FocalPrepError as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyError as e:  # unknown stage / episode selection
        if args.debug:
            raise
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug or an unforeseen input: one line, the traceback behind --debug
        if args.debug:
            raise
        print(f"error: {type(e).__name__}: {e}\n(this is unexpected: rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
