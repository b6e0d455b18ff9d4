"""A plain NumPy restatement of the per-block CTD loop, for tests and benchmarks.

Written the way the released reference code is structured (one block at a time, explicit
matrices, float64) and sharing no code with `ghap_jax.gmr`, so that agreement between the
two means something. Vectorised within a block only, as the reference is; for real work
use `ghap_jax.reduce`.
"""

from __future__ import annotations

import numpy as np


def cost_matrix(means, covs, comp_means, comp_covs, cost: str) -> np.ndarray:
    """(s, m) costs from the textbook formulas on explicit (s, m, 3, 3) tensors (float64)."""
    means, covs = np.asarray(means, np.float64), np.asarray(covs, np.float64)
    comp_means, comp_covs = np.asarray(comp_means, np.float64), np.asarray(comp_covs, np.float64)
    d = means[:, None, :] - comp_means[None, :, :]
    if cost == "frobenius":
        return np.sum(d**2, -1) + np.sum((covs[:, None] - comp_covs[None]) ** 2, (-1, -2))
    if cost == "kl":
        prec = np.linalg.inv(comp_covs)
        trace = np.einsum("mij,sji->sm", prec, covs)
        mahal = np.einsum("smi,mij,smj->sm", d, prec, d)
        logdet_comp = np.linalg.slogdet(comp_covs)[1]
        logdet = np.linalg.slogdet(covs)[1]
        return 0.5 * (trace + mahal - 3.0 + logdet_comp[None, :] - logdet[:, None])
    raise ValueError(cost)


def reduce_block(means: np.ndarray, covs: np.ndarray, weights: np.ndarray,
                 init_index: np.ndarray, *, cost: str = "frobenius", moment: bool = False,
                 max_iters: int = 100, rtol: float = 1e-4, atol: float = 0.0,
                 stop_on_rise: bool = False, stop_on_cycle: bool = False) -> dict:
    """Reduce one block (no padding) to len(init_index) components.

    Same stopping rule and empty-cluster rule as documented for ghap_jax: after each
    assignment the objective L is compared with the previous one; the update is applied,
    then the loop stops if |L_prev - L| <= max(atol, rtol * L_prev). An empty component
    is moved onto the Gaussian with the largest w_i * c_i (the first empty one per round).
    With `stop_on_rise`, a round whose objective exceeds the previous one ends the loop
    with the components of the previous round put back. With `stop_on_cycle`, the loop
    also stops (after the update) when the objective is within the tolerance of the one two
    rounds before.

    Returns:
      dict with means (m, 3), covs (m, 3, 3), weights (m,), assignment (s,),
      objective (float, input weight units), history (list), iterations (int),
      reseeded (int, rounds that moved an empty component).
    """
    means = np.asarray(means, np.float64)
    covs = np.asarray(covs, np.float64)
    total = float(np.sum(weights))
    w = np.asarray(weights, np.float64) / total
    comp_means = means[init_index].copy()
    comp_covs = covs[init_index].copy()
    m = len(init_index)
    prev = np.inf
    history = []
    iterations = reseeded = 0
    before = (comp_means.copy(), comp_covs.copy())
    for _ in range(max_iters):
        c = cost_matrix(means, covs, comp_means, comp_covs, cost)
        assignment = np.argmin(c, axis=1)
        served = c[np.arange(len(means)), assignment]
        objective = float(np.sum(w * served))
        history.append(objective * total)
        iterations += 1
        if stop_on_rise and np.isfinite(prev) and objective > prev:
            comp_means, comp_covs = before
            break
        before = (comp_means.copy(), comp_covs.copy())
        empty = []
        for j in range(m):
            members = assignment == j
            mass = w[members].sum()
            if mass <= 0:
                empty.append(j)
                continue
            share = w[members] / mass
            comp_means[j] = share @ means[members]
            comp_covs[j] = np.einsum("s,sij->ij", share, covs[members])
            if moment:
                d = means[members] - comp_means[j]
                comp_covs[j] += np.einsum("s,si,sj->ij", share, d, d)
        if empty:
            reseeded += 1
            donor = int(np.argmax(w * served))
            comp_means[empty[0]] = means[donor]
            comp_covs[empty[0]] = covs[donor]
        done = np.isfinite(prev) and abs(prev - objective) <= max(atol, rtol * prev)
        if stop_on_cycle and len(history) >= 3:
            two_back = history[-3] / total
            done = done or abs(two_back - objective) <= max(atol, rtol * two_back)
        prev = objective
        if done:
            break
    c = cost_matrix(means, covs, comp_means, comp_covs, cost)
    assignment = np.argmin(c, axis=1)
    objective = float(np.sum(w * c[np.arange(len(means)), assignment])) * total
    mass = np.array([w[assignment == j].sum() * total for j in range(m)])
    return dict(means=comp_means, covs=comp_covs, weights=mass, assignment=assignment,
                objective=objective, history=history, iterations=iterations, reseeded=reseeded)
