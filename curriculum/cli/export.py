"""``curriculum export``: a run's policy as TorchScript and ONNX files with a sidecar JSON
(curriculum/export.py). Every refusal comes in one line, before anything is exported."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from curriculum.cli import args as cli_args
from curriculum.cli.display import fail
from curriculum.experiments.console import console
from curriculum.run_dir import RunDir


def add_parser(sub: argparse._SubParsersAction) -> None:
    # Imported here, under main's Ctrl-C guard: curriculum.exported imports torch.
    from curriculum.exported import FILES

    p = sub.add_parser(
        "export",
        help="write a run's policy as TorchScript and ONNX files that map an observation to "
        "the car's action, with a sidecar JSON of the layouts",
        description="The stage's deterministic policy (the last stage's by default), its mirror "
        "symmetry and action mapping folded in, as DIR/policy.pt (TorchScript) and "
        "DIR/policy.onnx, described by DIR/policy.json; checked against the checkpoint on "
        "observations from its own episodes. `curriculum eval DIR` drives it. ONNX needs the "
        'export extra: pip install -e ".[export]".',
    )
    p.add_argument("source", metavar="RUN_OR_CHECKPOINT", help="run directory or checkpoint .pt")
    p.add_argument("--stage", help="which stage's policy (default: the last one)")
    p.add_argument("--best", action="store_true", help="the stage's best evaluation's checkpoint")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="where to write")
    p.add_argument(
        "--format",
        dest="formats",
        nargs="+",
        choices=list(FILES),
        default=list(FILES),
        help="what to write (default both)",
    )
    p.add_argument(
        "--check",
        type=cli_args.integer(0),
        default=10_000,
        metavar="N",
        help="observations from the policy's episodes the files are checked on (0: none)",
    )
    p.set_defaults(func=cmd_export)


def _unwritable(out: Path) -> str | None:
    """Why ``out`` cannot take an export, or None; creates nothing."""
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file; give a directory"
    if out.is_dir() and (RunDir(out).config.is_file() or RunDir(out).checkpoints.is_dir()):
        return f"--out {out} is a run directory; export into a directory of its own"
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"--out {out}: cannot write there, {existing} is a file"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        return f"--out {out}: cannot write there ({e.strerror or e} in {existing})"
    return None


def cmd_export(args: argparse.Namespace) -> int:
    from curriculum.export import TOLERANCE, missing_exporter
    from curriculum.exported import SIDECAR

    missing = missing_exporter(args.formats)
    if missing:
        return fail(missing)
    problem = _unwritable(args.out)
    if problem:
        return fail(problem)
    source = Path(args.source)
    if args.best and source.is_file():
        return fail(f"--best picks a run directory's best checkpoint; {source} is a file")

    from curriculum.evaluate import open_checkpoint
    from curriculum.export import export_checkpoint

    try:
        checkpoint = open_checkpoint(source, args.stage, args.best)
    except (FileNotFoundError, ValueError) as e:
        return fail(str(e))
    try:
        sidecar = export_checkpoint(checkpoint, args.out, args.formats, args.best, args.check)
    except OSError as e:
        return fail(f"--out {args.out}: cannot write there ({e.strerror or e})")
    written = [args.out / name for name in (*sidecar["files"].values(), SIDECAR)]
    console.print(
        f"wrote {', '.join(map(str, written))}: stage {checkpoint.stage.name} of {checkpoint.path}",
        highlight=False,
        soft_wrap=True,
        markup=False,
    )
    if "check" not in sidecar:
        return 0
    check = sidecar["check"]
    first, last = check["tracks"]
    over = []
    for fmt, diff in check["max_abs_diff"].items():
        if diff is None:
            console.print(f"{fmt} not checked: its runtime is not installed", highlight=False)
            continue
        worst = max(diff.values())
        console.print(
            f"{fmt}: largest action difference from the checkpoint {worst:.2g} on "
            f"{check['observations']:,} observations from its episodes on tracks {first}..{last}",
            highlight=False,
        )
        if worst > TOLERANCE:
            over.append(f"{fmt} by {worst:.2g}")
    if over:
        return fail(f"the export differs from the checkpoint: {', '.join(over)} > {TOLERANCE:g}", 1)
    return 0
