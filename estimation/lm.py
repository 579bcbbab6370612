"""Levenberg-Marquardt on a factor graph, one iteration at a time, so that the
reason it stopped can be told.

    outcome = optimise(graph, initial, options, ordering.flight_ordering(problem, initial))
    if outcome.values is None:
        ...  # outcome.status FAILED or DEGENERATE, outcome.reason says why

The stopping rules are SmootherOptions' (max_iterations, relative_error_tol,
absolute_error_tol), checked after every iteration with gtsam's own
checkConvergence. An expected failure (a singular system, an error that is no
longer finite, any other optimiser error) is an outcome with a status, not an
exception.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from skygraph.estimation.checks import first_line
from skygraph.estimation.types import CONVERGED, DEGENERATE, FAILED, MAX_ITERATIONS, SmootherOptions


@dataclass(frozen=True)
class LmOutcome:
    """How one Levenberg-Marquardt run ended."""

    status: str
    """CONVERGED, MAX_ITERATIONS, DEGENERATE or FAILED (skygraph.estimation.types)."""
    reason: str
    """Why it stopped, in words."""
    values: gtsam.Values | None
    """The solution; None when the run failed (status DEGENERATE or FAILED)."""
    iterations: int
    """Iterations run (0 when the optimiser could not start)."""


def lm_params(options: SmootherOptions, elimination: gtsam.Ordering | None = None) -> gtsam.LevenbergMarquardtParams:
    """gtsam's LM settings from the options' stopping rules; `elimination` the
    ordering (None: gtsam's default, COLAMD)."""
    params = gtsam.LevenbergMarquardtParams()
    if elimination is not None:
        params.setOrdering(elimination)
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(options.absolute_error_tol)
    return params


def optimise(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, options: SmootherOptions,
             elimination: gtsam.Ordering | None = None) -> LmOutcome:
    """LM from `initial` until the error decrease falls below the tolerances, the
    damping reaches its bound, or `options.max_iterations`. `elimination`: the
    ordering (skygraph.estimation.ordering.flight_ordering: cost per frame flat
    in the flight's length, where COLAMD's grows); None: COLAMD."""
    params = lm_params(options, elimination)
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        error = optimizer.error()
        while True:
            optimizer.iterate()
            new_error = optimizer.error()
            iterations = optimizer.iterations()
            if not np.isfinite(new_error):
                return LmOutcome(FAILED, f"error became {new_error} at iteration {iterations}", None, iterations)
            if gtsam.checkConvergence(options.relative_error_tol, options.absolute_error_tol, 0.0, error, new_error):
                return LmOutcome(CONVERGED, f"error decrease {error - new_error:.3g} below tolerance after "
                                 f"{iterations} iterations", optimizer.values(), iterations)
            if iterations >= options.max_iterations:
                return LmOutcome(MAX_ITERATIONS, f"stopped at max_iterations={options.max_iterations}, error still "
                                 f"decreasing by {error - new_error:.3g}", optimizer.values(), iterations)
            if optimizer.lambda_() > params.getlambdaUpperBound():
                return LmOutcome(CONVERGED, f"no further decrease found (LM damping at its bound) after "
                                 f"{iterations} iterations", optimizer.values(), iterations)
            error = new_error
    except RuntimeError as error:
        text = first_line(error)
        if "Indeterminant" in text or "indeterminant" in text:
            return LmOutcome(DEGENERATE, f"the linear system is singular ({text}): some state is unobservable", None, 0)
        return LmOutcome(FAILED, f"optimiser error: {text}", None, 0)


def optimise_to_tolerance(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values,
                          options: SmootherOptions) -> gtsam.Values:
    """gtsam's own LM loop (COLAMD, the same stopping rules), for a small problem
    whose failure is the caller's to handle: gtsam's RuntimeError propagates."""
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, lm_params(options)).optimize()
