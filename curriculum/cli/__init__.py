"""The ``curriculum`` command: run, resume, validate, evaluate and export curricula from YAML."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.markup import escape
from rich.table import Table

from curriculum.cli import args as cli_args
from curriculum.cli import export as cli_export
from curriculum.cli.display import RunProgress, print_table
from curriculum.cli.display import fail as _fail
from curriculum.experiments.console import console, stdout
from curriculum.run_dir import RunDir

# The rest (torch among it) imports inside main, where a Ctrl-C in the first second is caught.
if TYPE_CHECKING:
    from curriculum.config import RunConfig


def _train(run, display: RunProgress) -> int:
    from curriculum.runner import ForcedStop, RunError

    try:
        with display.bar:
            status = run.train()
    except RunError as e:
        return _fail(str(e), 1)
    except ForcedStop:
        console.print(
            "stopped at once by a second signal: nothing was saved now; "
            f"`curriculum resume {run.dir}` continues from the last checkpoint written"
        )
        return 130
    except KeyboardInterrupt:
        if run.status != "interrupted":  # before Run.train took over Ctrl-C: nothing saved
            console.print(
                f"interrupted before training began; nothing new was saved: `curriculum resume "
                f"{run.dir}` continues from its last checkpoint, or afresh where it has none"
            )
            return 130
        console.print(
            f"interrupted: checkpoint written to {RunDir(run.dir).latest}; "
            f"continue with `curriculum resume {run.dir}`"
        )
        return 130
    console.print(f"run {status}: {run.dir}")
    parts = ", ".join(f"{k.replace('_', ' ')} {v / 60:.1f}" for k, v in run.time_spent.items())
    console.print(f"wall time {run.elapsed / 60:.1f} min ({parts} min; state.json's time_s)")
    if run.last_eval:
        print_table(run.last_eval, run.stage.kind, title=f"{run.config.name}: {run.stage.name}")
        if run.stage.hand_over.weights == "best":
            seed = run.config.eval.seed
            console.print(
                f"The stage chose these weights on its evaluation tracks ({seed}..); for an "
                f"unbiased figure: curriculum eval {run.dir} --seed {seed + 1000}"
            )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from curriculum.runner import Run, RunError

    overrides = {"seed": args.seed} if args.seed is not None else {}
    if args.torch_threads is not None:
        overrides["torch_threads"] = args.torch_threads
    config = _run_config(args.config, overrides, args.set or [])
    default = Path("runs") / (
        config.name if args.seed is None else f"{config.name}_seed{args.seed}"
    )
    run_dir = args.run_dir or default
    if args.resume:
        return _resume(run_dir, config, args.force)
    if (args.from_stage is None) != (args.init is None):
        return _fail("--from-stage and --init go together")
    if args.overwrite and cli_args.holds_cwd(run_dir) and any(run_dir.iterdir()):
        return _fail(
            f"--run-dir {run_dir} is the current directory or holds it: --overwrite would "
            "delete the directory you are in; run from elsewhere"
        )
    if not args.overwrite and cli_args.never_checkpointed(RunDir(run_dir)):
        return _fail(
            f"run directory {run_dir} holds a run stopped before its first checkpoint (no "
            f"training was saved): `curriculum resume {run_dir}` starts it afresh from its "
            "config.yaml, --overwrite replaces it with this config"
        )
    display = RunProgress()
    with _locked(run_dir) as locked:
        if not locked:
            return 2
        try:
            run = Run(config, run_dir, progress=display)
            if args.init is not None:
                run.init_from(args.init, args.from_stage)  # checks before creating the run dir
            run.create(overwrite=args.overwrite)
        except (RunError, FileNotFoundError, ValueError) as e:
            return _fail(str(e))
        return _train(run, display)


def _run_config(path: str, overrides: dict[str, Any], sets: list[str]) -> RunConfig:
    """``path``'s config with each ``--set KEY=VALUE`` applied (one value each: a grid is
    ``curriculum sweep``'s), then ``overrides`` (top-level keys)."""
    from curriculum.config import ConfigError, parse_config, read_yaml
    from curriculum.experiments.sweep_plan import SweepError, parse_set, with_overrides

    changes: dict[str, Any] = {}
    for item in sets:
        try:
            key, values = parse_set(item)
        except SweepError as e:
            raise ConfigError(f"{path}: {e}") from None
        if len(values) != 1:
            raise ConfigError(
                f"{path}: --set {item!r} gives {len(values)} values; a run takes one "
                "(`curriculum sweep` runs one variant per value)"
            )
        changes[key] = values[0]
    data, source = read_yaml(path), str(path)
    if isinstance(data, dict):  # else parse_config names what the file holds instead
        data, source = with_overrides(data, changes, path)
        data = {**data, **overrides}
    return parse_config(data, source)


@contextlib.contextmanager
def _locked(run_dir: Path) -> Iterator[bool]:
    """Hold ``run_dir``'s lock (curriculum.run_dir) for the block; False, with the error
    printed, where another process holds it."""
    from curriculum.run_dir import RunDirLocked, run_lock

    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(run_lock(run_dir, wait=False))
        except RunDirLocked as e:
            _fail(str(e))
            yield False
            return
        yield True


def _config_changed(saved: RunConfig, given: RunConfig | None, force: bool) -> str | None:
    """Why resuming with ``given`` (--config) instead of the run's ``saved`` config is refused,
    or None."""
    from curriculum.config_diff import config_diff

    if given is None or given == saved or force:
        return None
    diff = config_diff(saved.model_dump(mode="json"), given.model_dump(mode="json"))
    return (
        "the config differs from the run's saved one:\n"
        + "\n".join(f"  {k}: saved {a!r} -> given {b!r}" for k, a, b in diff)
        + "\npass --force to resume with the given config anyway"
    )


def _resume(run_dir: Path, config: RunConfig | None, force: bool) -> int:
    latest = RunDir(run_dir).latest
    if not latest.is_file() and not cli_args.never_checkpointed(RunDir(run_dir)):
        return _fail(f"nothing to resume: {latest} does not exist")
    with _locked(run_dir) as locked:
        if not locked:
            return 2
        if latest.is_file():
            return _resume_locked(run_dir, latest, config, force)
        if not cli_args.never_checkpointed(RunDir(run_dir)):  # changed before the lock was ours
            return _fail(f"nothing to resume: {latest} does not exist")
        return _restart(run_dir, config, force)


def _restart(run_dir: Path, config: RunConfig | None, force: bool) -> int:
    """Start afresh, from its config.yaml, a run stopped before its first checkpoint."""
    from curriculum.config import load_config
    from curriculum.runner import Run, RunError

    saved = load_config(RunDir(run_dir).config)
    refusal = _config_changed(saved, config, force)
    if refusal:
        return _fail(refusal)
    console.print(
        f"{run_dir} was stopped before its first checkpoint: starting it afresh from its "
        "config.yaml"
    )
    display = RunProgress()
    try:
        run = Run(config or saved, run_dir, progress=display)
        run.create(overwrite=True)  # only what the stopped run wrote (never_checkpointed)
    except (RunError, ValueError) as e:
        return _fail(str(e))
    return _train(run, display)


def _resume_locked(run_dir: Path, latest: Path, config: RunConfig | None, force: bool) -> int:
    from curriculum.checkpoint import UnreadableCheckpoint
    from curriculum.config import ConfigError, dump_config
    from curriculum.runner import Run, RunError

    display = RunProgress()
    try:
        run = Run.from_checkpoint(latest, run_dir)
    except UnreadableCheckpoint as e:
        return _fail(RunDir(run_dir).unreadable_latest(e))
    except (ValueError, ConfigError, RunError) as e:
        return _fail(str(e))
    changed = config is not None and config != run.config
    if changed:
        refusal = _config_changed(run.config, config, force)
        if refusal:
            return _fail(refusal)
    if run.status in ("finished", "stopped"):
        console.print(f"the run in {run_dir} has already {run.status}; nothing to resume")
        return 0
    if changed:  # --force: the run built anew from the given config, the checkpoint's state
        try:
            run = Run.from_checkpoint(latest, run_dir, config=config)
        except RunError as e:
            return _fail(f"cannot resume {run_dir} with the given --config: {e}")
        run.paths.config.write_text(dump_config(config))
    run.progress = display
    console.print(
        f"resuming {run_dir} in stage {run.stage.name} at {run.trainer.env_steps} env steps"
    )
    return _train(run, display)


def cmd_resume(args: argparse.Namespace) -> int:
    from curriculum.config import load_config

    config = load_config(args.config) if args.config else None
    return _resume(args.run_dir, config, args.force)


def _command_line(words: list[str], options: list[tuple[str, Any]]) -> list[str]:
    """The command again, as sweep.json and report.md record it: ``words``, then each option
    given (not None or False): a flag alone for True, the flag and each item of a list, else
    the flag and the value as text."""
    out = list(words)
    for flag, value in options:
        if value is None or value is False:
            continue
        items = [] if value is True else value if isinstance(value, list) else [value]
        out += [flag, *map(str, items)]
    return out


def cmd_sweep(args: argparse.Namespace) -> int:
    # Ray itself is imported only when the sweep runs.
    from curriculum.experiments.sweep import SweepInterrupted, run_sweep
    from curriculum.experiments.sweep_plan import SweepError, parse_seeds, plan_sweep

    argv = _command_line(
        ["curriculum", "sweep", args.config, "--seeds", args.seeds],
        [("--jobs", args.jobs), ("--address", args.address)]
        + [("--sweep-dir", args.sweep_dir or None)]
        + [("--set", item) for item in args.set or []]
        + [("--ablate", item) for item in args.ablate or []]
        + [("--algo", args.algo), ("--overwrite", args.overwrite)],
    )
    try:
        seeds = parse_seeds(args.seeds)
        tasks = plan_sweep(
            args.config, seeds, args.set or [], args.algo, args.sweep_dir, args.ablate or []
        )
        results = run_sweep(
            tasks, jobs=args.jobs, address=args.address, overwrite=args.overwrite, argv=argv
        )
    except SweepError as e:
        return _fail(str(e))
    except KeyboardInterrupt as e:
        where = "what each task wrote is in its run directory's state.json"
        lines = e.lines if isinstance(e, SweepInterrupted) else [where]
        console.print("interrupted:", highlight=False)
        for line in lines:
            console.print(f"  {escape(line)}", highlight=False, soft_wrap=True)
        console.print("the same command continues the sweep", highlight=False)
        return 130
    return 1 if any(r.failed for r in results) else 0


def cmd_validate(args: argparse.Namespace) -> int:
    from curriculum.config import load_config

    config = load_config(args.config)
    table = Table(title=f"{config.name}: {len(config.stages)} stage(s), seed {config.seed}")
    for column in (
        "stage",
        "kind",
        "budget (steps)",
        "min steps",
        "criteria",
        "patience",
        "at budget",
    ):
        table.add_column(column)
    for s in config.stages:
        criteria = ", ".join(map(str, s.criteria)) or "-"
        if s.speed_levels is not None:  # the levels first: the criteria count at the last
            levels = s.speed_levels
            ranges = " -> ".join(f"[{lo:g}, {hi:g}]" for lo, hi in levels.ranges)
            advance = ", ".join(map(str, levels.advance))
            criteria = f"speed_range {ranges}, up a level on {advance}; then {criteria}"
        table.add_row(
            s.name,
            s.kind,
            f"{s.max_steps:,}" + (" + unused" if s.takes_unused_budget else ""),
            f"{s.min_steps:,}",
            criteria,
            str(s.patience),
            s.on_budget_exhausted,
        )
    stdout().print(table)
    ev = config.eval
    stdout().print(
        f"evaluation every {ev.every_steps:,} steps on {ev.episodes} tracks seeded from "
        f"{ev.seed}; total budget {sum(s.max_steps for s in config.stages):,} steps"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from curriculum.evaluate import EvalTarget

    try:
        target = EvalTarget.open(
            args.target,
            stage=args.stage,
            controller=args.controller,
            best=args.best,
            segment_rule=args.segment_rule,
        )
    except (FileNotFoundError, ValueError, ImportError) as e:  # ImportError: a runtime to install
        return _fail(str(e))
    for note in target.notes:
        console.print(f"[yellow]warning:[/yellow] {escape(note)}", highlight=False, soft_wrap=True)
    seed = target.config.eval.seed if args.seed is None else args.seed
    seeds = list(range(seed, seed + args.episodes))
    drawn = args.plot is not None or args.speed_profile is not None
    metrics, episodes = target.evaluate(seeds, record_positions=drawn)
    stdout().print(
        f"{target.label} on tracks {seeds[0]}..{seeds[-1]}",
        soft_wrap=True,
        markup=False,
        highlight=False,
    )
    print_table(metrics, target.stage.kind, title=target.stage.name)
    if args.json:
        from curriculum.checkpoint import write_json

        write_json(args.json, {**metrics, "source": target.label, "seeds": seeds})
        console.print(f"wrote {args.json}")
    if args.plot:
        target.plot(episodes, args.plot, color_by=args.color_by)
        console.print(f"wrote {args.plot}")
    if args.speed_profile:
        try:
            target.plot_speed_profile(episodes[0], args.speed_profile)
        except ValueError as e:
            return _fail(str(e))
        console.print(f"wrote {args.speed_profile}")
    if args.video:
        from curriculum.video import record_video

        try:
            video = record_video(
                target,
                seeds[0],
                args.video,
                fps=args.video_fps,
                seconds=args.video_seconds,
                scale=args.video_scale,
            )
        except (ValueError, ImportError) as e:
            return _fail(str(e))
        console.print(
            f"wrote {video['path']}: track {seeds[0]}, {video['seconds']:.1f} s driven, "
            f"{video['frames']} frames at {video['fps']:g} fps"
        )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    import shlex

    from curriculum.experiments.report import ReportError, write_report

    command = _command_line(
        ["curriculum", "report", *args.paths],
        [("--out", args.out or None), ("--metric", args.metrics or None)]
        + [("--reps", args.reps), ("--test-seed", args.test_seed)],
    )
    try:
        path = write_report(
            args.paths, args.out, args.metrics, args.reps, shlex.join(command), args.test_seed
        )
    except ReportError as e:
        return _fail(str(e))
    print(path.read_text())  # plain markdown: rich would rewrap the tables
    console.print(f"wrote {path}")
    return 0


def cmd_peer(args: argparse.Namespace) -> int:
    from curriculum.config import load_config
    from curriculum.experiments.peers import PeerError, train_peer

    overrides = {"seed": args.seed} if args.seed is not None else None
    config = load_config(args.config, overrides)
    name = f"{config.name}_{args.algo}" + ("" if args.seed is None else f"_seed{args.seed}")
    run_dir = args.run_dir or Path("runs") / name
    display = RunProgress()
    with _locked(run_dir) as locked:
        if not locked:
            return 2
        try:
            with display.bar:
                status = train_peer(args.algo, config, run_dir, progress=display)
        except PeerError as e:
            return _fail(str(e))
    if status == "interrupted":
        console.print(
            f"interrupted: checkpoint in {RunDir(run_dir).checkpoints}; run the same "
            "command again to resume"
        )
        return 130
    console.print(f"peer run {status}: {run_dir}")
    handed = RunDir(run_dir).eval_json(config.stages[0].name)
    if handed.is_file():
        import json

        metrics = json.loads(handed.read_text())
        print_table(metrics, config.stages[0].kind, title=f"{name}: {metrics['handed_over']}")
        console.print(
            f"Chosen on the evaluation tracks ({config.eval.seed}..); for an unbiased figure: "
            f"curriculum eval {run_dir} --seed {config.eval.seed + 1000}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from curriculum.evaluate import CONTROLLERS
    from curriculum.video import FORMATS, FPS

    parser = cli_args.Parser(
        prog="curriculum", description="Curriculum learning for race-car path following."
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=cli_args.Parser)
    output = cli_args.output_file

    p = sub.add_parser("run", help="train a run config")
    p.add_argument("config", help="YAML run config, e.g. configs/full.yaml")
    p.add_argument(
        "--run-dir", type=cli_args.run_dir, help="where to write the run (default runs/<name>)"
    )
    p.add_argument("--seed", type=int, help="override the config's seed")
    p.add_argument(
        "--torch-threads",
        type=int,
        help="override the config's torch_threads: on an otherwise idle 2-core machine, 2 "
        "learn ~1.2x faster (another draw: the products sum in another order)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    p.add_argument("--force", action="store_true", help="with --resume: accept a changed config")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="change a config key (dotted, list items by index: stages.3.learner.tau=0.001); "
        "the value is YAML; repeatable; the run dir's config.yaml records the result",
    )
    p.add_argument("--from-stage", help="start at this stage (with --init)")
    p.add_argument(
        "--init",
        help="checkpoint whose agent and replay buffer the run starts from (the buffer only "
        "where the stage keeps or relabels its replay)",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("resume", help="continue a run from its latest checkpoint")
    p.add_argument("run_dir", type=cli_args.run_dir)
    p.add_argument("--config", help="check (or with --force, replace) the run's config")
    p.add_argument("--force", action="store_true", help="resume even if --config differs")
    p.set_defaults(func=cmd_resume)

    p = sub.add_parser("validate", help="check a config and print its plan")
    p.add_argument("config")
    p.set_defaults(func=cmd_validate)

    from agents.peers import PEER_ALGOS  # names only: the libraries load when a peer trains

    p = sub.add_parser(
        "peer",
        help="train a peer library's algorithm (SB3 TD3/SAC/PPO/DDPG, rsl-rl PPO) at its "
        "defaults on a single-stage config's task; resumes the run dir's checkpoint if any",
    )
    p.add_argument("algo", choices=PEER_ALGOS, help="the peer algorithm")
    p.add_argument("config", help="single-stage YAML run config, e.g. configs/fixed_speed.yaml")
    p.add_argument("--seed", type=int, help="override the config's seed")
    p.add_argument(
        "--run-dir",
        type=cli_args.run_dir,
        help="where to write the run (default runs/<name>_<algo>)",
    )
    p.set_defaults(func=cmd_peer)

    p = sub.add_parser(
        "sweep",
        help="train a config over seeds, --set and --ablate variants and learners as Ray tasks",
        description="One run per (learner, --set combination, --ablate variant, seed) in "
        "SWEEP_DIR/<label>_seed<N>, "
        "with SWEEP_DIR/sweep.json for `curriculum report SWEEP_DIR`. Started again, it skips "
        "finished runs and resumes interrupted ones. Needs Ray: pip install -e '.[sweep]'.",
    )
    p.add_argument("config", help="YAML run config, e.g. configs/fixed_speed.yaml")
    p.add_argument(
        "--seeds", required=True, help="training seeds: 0-9, 0,3,5 or 0-4,7 (1,000 at most)"
    )
    p.add_argument(
        "--jobs",
        type=int,
        help="runs at once (1 or more) on the local Ray, one CPU each (default: this "
        "machine's CPUs)",
    )
    p.add_argument(
        "--address",
        help="run on this Ray cluster instead (e.g. auto or ray://head:10001); every node "
        "needs the project installed and the sweep dir on a filesystem all nodes share",
    )
    p.add_argument("--sweep-dir", help="where the runs go (default sweeps/<config name>)")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=V1,V2",
        help="grid over a config key (dotted, list items by index: stages.0.max_steps=3000); "
        "values are YAML; repeat for a product grid; not seed (use --seeds)",
    )
    p.add_argument(
        "--ablate",
        action="append",
        metavar="VARIANT",
        help="also run a variant of the curriculum, labelled <name>-<variant>: drop:STAGE, "
        "last-alone (the last stage from scratch, the whole budget) or scale:STAGE=FACTOR "
        "(its max_steps); repeat for more; the config itself runs too",
    )
    p.add_argument(
        "--algo",
        nargs="+",
        default=["td3"],
        help="learners: td3 (this project's run of the config) and/or peers, by their "
        "`curriculum peer` names (sb3_td3, sb3_sac, sb3_ppo, sb3_ddpg, rsl_rl_ppo)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete and retrain run dirs that hold another config's run (otherwise they fail)",
    )
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("eval", help="evaluate a run, a checkpoint or a classical controller")
    p.add_argument(
        "target",
        help="run directory, checkpoint .pt, config .yaml with --controller, or an exported "
        "policy (curriculum export's directory, or its .onnx or TorchScript file)",
    )
    p.add_argument(
        "--episodes", type=cli_args.integer(1), default=10, help="tracks to drive (default 10)"
    )
    p.add_argument(
        "--seed",
        type=cli_args.integer(0),
        help="first track seed (default: the run's eval seed)",
    )
    p.add_argument("--stage", help="which stage's checkpoint and task (default: the last one)")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="evaluate a classical controller: PID steering at the task's speeds (pid), or "
        "with gas and brake following the tuned best constant speed or the curvature speed "
        "planner, or the near-limit racing anchor (a friction-limited speed profile with "
        "pure-pursuit steering) (agents/classical.py; acceleration stages)",
    )
    p.add_argument(
        "--best",
        action="store_true",
        help="the stage's best checkpoint (chosen on the eval tracks: pass another --seed)",
    )
    p.add_argument(
        "--segment-rule",
        choices=["paper", "nearest"],
        help="score under this nearest-segment rule instead of the one the stage trained on",
    )
    p.add_argument("--json", type=output(), help="write the metrics here")
    p.add_argument(
        "--plot", type=output(cli_args.PLOT_SUFFIXES), help="draw the driven laps into this PNG"
    )
    p.add_argument(
        "--color-by", choices=["cte", "speed"], default="cte", help="colour of --plot's lines"
    )
    p.add_argument(
        "--speed-profile",
        type=output(cli_args.FIGURE_SUFFIXES),
        help="draw the first track's speed against distance along the lap, with the track's "
        "curvature and the lap-time anchors on the same track, into this PNG "
        "(acceleration stages)",
    )
    p.add_argument(
        "--video",
        type=output(tuple(FORMATS)),
        help="record the first track's episode from the renderer into this .mp4 or .gif",
    )
    p.add_argument(
        "--video-fps",
        type=cli_args.number(0, FPS),
        help=f"frames per second, up to {FPS} (default {FPS} MP4, 25 GIF)",
    )
    p.add_argument(
        "--video-seconds",
        type=cli_args.number(1 / FPS, low_open=False),
        help="stop the video after this many seconds",
    )
    p.add_argument(
        "--video-scale",
        type=cli_args.number(0),
        default=1.0,
        help="frame size relative to 600x400 pixels",
    )
    p.set_defaults(func=cmd_eval)

    cli_export.add_parser(sub)

    p = sub.add_parser(
        "report",
        help="tables over seeds (IQM, 95%% bootstrap interval, median) and learning curves",
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="run directories, sweep directories (sweep.json) or directories of run "
        "directories; LABEL=PATH names the group of the runs under PATH",
    )
    p.add_argument("--out", help="where to write report.md (default reports/<first PATH's name>)")
    p.add_argument(
        "--metric",
        dest="metrics",
        nargs="+",
        action="extend",
        help="eval metrics to draw against env steps (default avg_cte avg_reward_per_step)",
    )
    p.add_argument(
        "--reps",
        type=int,
        help="bootstrap replications (default 10,000 for the tables, 2,000 per curve)",
    )
    p.add_argument(
        "--test-seed",
        type=int,
        help="first test track (default 1000001000): report on another held-out set",
    )
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        from curriculum.config import ConfigError

        args = build_parser().parse_args(argv)
        try:
            return args.func(args)
        except ConfigError as e:
            return _fail(str(e))
    except KeyboardInterrupt:  # before a command's own handling of Ctrl-C (imports, env set-up)
        console.print("interrupted (Ctrl-C)")
        return 130
