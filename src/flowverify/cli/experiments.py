"""The main job: ``demo``, ``experiment``."""

from __future__ import annotations

from pathlib import Path

from flowverify.cli.options import default_data


def _print_table1(summary: dict, out: str) -> None:
    from flowverify.experiments.report import table1

    for family, fam in summary["families"].items():
        print(f"\n{family} (test split)\n{table1(fam)}", end="")
    print(
        f"\nwall time {summary['wall_seconds'] / 60:.1f} min, peak memory "
        f"{summary['peak_memory_mb']:.0f} MB; report: {Path(out) / 'report.md'}"
    )


def cmd_demo(args) -> int:
    from flowverify.experiments.config import ExperimentConfig
    from flowverify.experiments.runner import run_experiment

    config = ExperimentConfig.for_preset(args.preset, jobs=args.jobs)
    _print_table1(run_experiment(config, args.out, args.data), args.out)
    return 0


def cmd_experiment(args) -> int:
    from flowverify.experiments.config import ExperimentConfig
    from flowverify.experiments.runner import run_experiment

    config = ExperimentConfig.from_file(args.config)
    _print_table1(run_experiment(config, args.out, args.data), args.out)
    return 0


def register(sub) -> None:

    p = sub.add_parser(
        "demo",
        help="the main job: benchmark -> detector -> SIFTVerify / FlowVerify -> report",
    )
    p.add_argument("--preset", choices=("tiny", "small"), default="small")
    p.add_argument("--out", default="demo", help="report folder (default: demo)")
    p.add_argument("--jobs", type=int, default=2, help="processes for verification")
    p.add_argument("--data", default=default_data(), help="folder with eth80/, bsds500/, coco128/")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "experiment", help="the demo's pipeline with settings from a JSON file (any preset)"
    )
    p.add_argument("--config", required=True, help="JSON settings (see ExperimentConfig)")
    p.add_argument("--out", required=True, help="report folder; a re-run resumes there")
    p.add_argument("--data", default=default_data(), help="folder with eth80/, bsds500/, coco128/")
    p.set_defaults(func=cmd_experiment)
