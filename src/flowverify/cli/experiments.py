"""The main job: ``demo``, ``experiment``."""

from __future__ import annotations

from flowverify.cli.options import add_data_option, add_precision_option, int_range
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.report import console_summary
from flowverify.experiments.runner import run_experiment
from flowverify.formats.outputs import check_outputs


def cmd_demo(args) -> int:
    check_outputs(work_dirs=[args.out])
    shift = None if args.shift == "none" else args.shift
    config = ExperimentConfig.for_preset(
        args.preset, jobs=args.jobs, shift=shift, detector_precision=args.precision
    )
    print(console_summary(run_experiment(config, args.out, args.data), args.out), end="")
    return 0


def cmd_experiment(args) -> int:
    check_outputs(inputs=[args.config], work_dirs=[args.out])
    config = ExperimentConfig.from_file(args.config)
    print(console_summary(run_experiment(config, args.out, args.data), args.out), end="")
    return 0


def register(sub) -> None:

    p = sub.add_parser(
        "demo",
        help="the main job: benchmark -> detector -> SIFTVerify / FlowVerify -> report",
    )
    p.add_argument("--preset", choices=("tiny", "small"), default="small")
    p.add_argument("--out", default="demo", help="report folder (default: demo)")
    p.add_argument("--jobs", type=int_range(1, 256), default=2, help="processes for verification")
    p.add_argument(
        "--shift",
        choices=("none", "realistic", "both"),
        default="both",
        help="the families as they are (none), their shifted variants (realistic: bench generate "
        "--shift realistic) or both (the default: every choice is then measured on shifted and "
        "unshifted test splits)",
    )
    add_precision_option(p)
    add_data_option(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "experiment", help="the demo's pipeline with settings from a JSON file (any preset)"
    )
    p.add_argument("--config", required=True, help="JSON settings (see ExperimentConfig)")
    p.add_argument("--out", required=True, help="report folder; a re-run resumes there")
    add_data_option(p)
    p.set_defaults(func=cmd_experiment)
