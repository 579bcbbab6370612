"""`skygraph evaluate`: estimates of `track` against the ground truth of `simulate`."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "compare estimates with ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compare a track output directory with simulated ground truth: every target CSV present in both, "
        "and camera.csv. Prints a table (errors in cm, horizontal percentiles 50/75/95 as in the paving paper) "
        "and writes ESTIMATE_DIR/metrics.json. A parking truth (truth/vehicle.csv and truth/spots.csv) takes "
        "a park output directory instead and prints the parking thesis's Table 3.1 (MAE, MAE + 1 sigma, RMS, "
        "ARE over 0-2, 2-10 and 0-10 m of true distance) beside the thesis's figures, corner recall and "
        "precision, map and vehicle errors."
    )
    parser.add_argument("--estimate", metavar="DIR", type=Path, required=True,
                        help="output directory of skygraph track (or skygraph park)")
    parser.add_argument("--truth", metavar="DIR", type=Path, required=True,
                        help="output directory of skygraph simulate (containing truth/), or its truth/ directory")
    parser.add_argument("--corner-tolerance", metavar="M", type=float, default=0.10,
                        help="parking: an estimated spot corner within M metres of a truth corner (after aligning "
                             "the maps) is a match (default 0.10)")


def evaluate_request(args: argparse.Namespace):
    """The EvaluateRequest of `skygraph evaluate ...`."""
    from skygraph.evaluate import EvaluateRequest

    return EvaluateRequest(estimate=args.estimate, truth=args.truth, corner_tolerance_m=args.corner_tolerance)


def run(args: argparse.Namespace) -> int:
    from skygraph.evaluate import format_table, run_evaluate

    outcome = run_evaluate(evaluate_request(args))
    print(format_table(outcome.evaluation))
    return 0
