"""`skygraph evaluate`: estimates of `track` against the ground truth of `simulate`."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "compare estimates with ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compare a track output directory with simulated ground truth: every target CSV present in both, "
        "and camera.csv. Prints a table (errors in cm, horizontal percentiles 50/75/95 as in the paving paper) "
        "and writes ESTIMATE_DIR/metrics.json."
    )
    parser.add_argument("--estimate", metavar="DIR", type=Path, required=True, help="output directory of skygraph track")
    parser.add_argument("--truth", metavar="DIR", type=Path, required=True,
                        help="output directory of skygraph simulate (containing truth/), or its truth/ directory")


def run(args: argparse.Namespace) -> int:
    from skygraph.evaluate import evaluate_dirs, format_table
    from skygraph.outputs import write_json

    evaluation = evaluate_dirs(args.estimate, args.truth)
    print(format_table(evaluation))
    write_json(args.estimate / "metrics.json", evaluation.to_dict())
    return 0
