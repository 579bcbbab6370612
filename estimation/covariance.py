"""Marginal covariances of many variables from one elimination, by recursion down
the Bayes tree: the exact answer of gtsam.Marginals at a fraction of its cost.

    covariances = marginal_covariances(graph, values, wanted_keys, ordering)

gtsam.Marginals answers each key on its own: the clique's separator marginal
(cached), then an elimination of the clique's marginal down to the key, both
small factor graphs built and ordered by COLAMD in C++, a fixed cost per key
whatever the flight's length. Here the cliques holding a
wanted key and their ancestors are visited once, root first, with dense
algebra on each clique's square-root conditional R x_F + S x_S = d:

    cov_FS = -R^-1 S cov_SS
    cov_FF = R^-1 R^-T + R^-1 S cov_SS S^T R^-T

where cov_SS, the separator's marginal, is a block of the parent clique's
joint (a separator lies in its parent's frontal and separator variables). No
approximation: the result equals gtsam.Marginals to rounding
(tests/test_covariance.py). Cliques without a wanted key below them (the
corner points under every camera) are never touched.

With skygraph.estimation.ordering's elimination the cost per frame is flat in
the flight's length (scripts/bench_smoother.py compares it with gtsam.Marginals).
"""

from __future__ import annotations

from typing import Iterable

import gtsam
import numpy as np
from scipy.linalg.lapack import dtrtri


def marginal_covariances(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    wanted: Iterable[int],
    ordering: gtsam.Ordering | None = None,
) -> dict[int, np.ndarray]:
    """Marginal covariance (in each variable's tangent space, gtsam's convention)
    of every wanted key, from the graph linearised at `values` and eliminated in
    `ordering` (COLAMD when None). RuntimeError when the system is singular."""
    linear = graph.linearize(values)
    if ordering is None:
        ordering = gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    tree = linear.eliminateMultifrontal(ordering)
    return bayes_tree_covariances(tree, values.dims(), wanted)


def bayes_tree_covariances(tree: gtsam.GaussianBayesTree, dims: dict[int, int],
                           wanted: Iterable[int]) -> dict[int, np.ndarray]:
    """Marginal covariance of every wanted key of an eliminated linear system;
    `dims` maps each key to its dimension."""
    wanted = list(dict.fromkeys(int(k) for k in wanted))
    cliques, children, roots = _cliques_above(tree, wanted)
    wanted_in: dict[int, list[int]] = {}
    for key in wanted:
        wanted_in.setdefault(_clique_id(tree[key]), []).append(key)

    covariances: dict[int, np.ndarray] = {}
    # (clique id, separator marginal in the order of the conditional's parents)
    pending: list[tuple[int, np.ndarray]] = [(root, np.zeros((0, 0))) for root in roots]
    while pending:
        clique_id, separator_cov = pending.pop()
        conditional = cliques[clique_id].conditional()
        joint = _clique_joint(conditional, separator_cov)
        start, offset = {}, 0
        for key in conditional.keys():
            start[key] = offset
            offset += dims[key]
        for key in wanted_in.get(clique_id, ()):
            first = start[key]
            covariances[key] = joint[first:first + dims[key], first:first + dims[key]].copy()
        for child_id in children.get(clique_id, ()):
            child = cliques[child_id].conditional()
            separator = _parents(list(child.keys()), child.R().shape[0], dims)
            index = [i for key in separator for i in range(start[key], start[key] + dims[key])]
            pending.append((child_id, joint[index][:, index]))

    for key, cov in covariances.items():
        if not np.all(np.isfinite(cov)):
            raise RuntimeError(f"non-finite covariance of {gtsam.DefaultKeyFormatter(key)}")
    return covariances


def translation_cov_site(site_T_body: gtsam.Pose3, cov6: np.ndarray) -> np.ndarray:
    """The 3x3 translation block of a Pose3 tangent covariance (rotation, then
    translation, body axes) rotated into the site frame, m^2."""
    R = site_T_body.rotation().matrix()
    return R @ cov6[3:, 3:] @ R.T


def _clique_id(clique) -> int:
    return int(clique.conditional().firstFrontalKey())


def _cliques_above(tree, wanted):
    """The cliques holding a wanted key and all their ancestors (by first frontal
    key), each clique's needed children, and the roots among them."""
    cliques: dict[int, object] = {}
    children: dict[int, list[int]] = {}
    roots: list[int] = []
    for key in wanted:
        clique = tree[key]
        child_id = None
        while True:
            clique_id = _clique_id(clique)
            known = clique_id in cliques
            if child_id is not None:
                children.setdefault(clique_id, []).append(child_id)
            if known:
                break
            cliques[clique_id] = clique
            if clique.isRoot():
                roots.append(clique_id)
                break
            child_id, clique = clique_id, clique.parent()
    return cliques, children, roots


def _parents(clique_keys: list[int], frontal_dim: int, dims: dict[int, int]) -> list[int]:
    """The separator keys of a conditional: those after its frontal block."""
    total = 0
    for i, key in enumerate(clique_keys):
        if total == frontal_dim:
            return clique_keys[i:]
        total += dims[key]
    return []


def _clique_joint(conditional: gtsam.GaussianConditional, separator_cov: np.ndarray) -> np.ndarray:
    """Joint covariance of a clique's frontal and separator variables, in the
    conditional's key order, given its separator's marginal."""
    R = np.asarray(conditional.R())
    model = conditional.get_model()
    if model is not None:
        # Whiten: a conditional from QR may carry its own sigmas.
        R = R / np.asarray(model.sigmas())[:, None]
    # LAPACK's triangular inverse directly: scipy.linalg.solve_triangular took about
    # 4 ms for a 6x6 block on this loaded 2-core machine (OpenBLAS threads), dtrtri 1 us.
    R_inv, info = dtrtri(R, lower=0)
    if info != 0:
        raise RuntimeError(f"singular conditional on {gtsam.DefaultKeyFormatter(conditional.firstFrontalKey())}")
    own = R_inv @ R_inv.T
    if separator_cov.shape[0] == 0:
        return own
    S = np.asarray(conditional.S())
    if model is not None:
        S = S / np.asarray(model.sigmas())[:, None]
    A = R_inv @ S
    f = R.shape[0]
    joint = np.empty((f + S.shape[1], f + S.shape[1]))
    cross = joint[:f, f:]
    np.matmul(-A, separator_cov, out=cross)
    joint[:f, :f] = own - cross @ A.T
    joint[f:, :f] = cross.T
    joint[f:, f:] = separator_cov
    return joint
