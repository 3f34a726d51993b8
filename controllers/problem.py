"""A quadratic program as data, and how objective and constraint pieces stack into one.

Every controller here solves::

    minimise   ½ xᵀ P x + qᵀ x
    subject to l ≤ A x ≤ u,   lb ≤ x ≤ ub

Tasks contribute ``Objective`` pieces (P, q); limits contribute ``Constraint``
rows (A, l, u) or ``Bounds`` on the variables (intersected). ``stack`` sums the
objectives, concatenates the rows and intersects the bounds. Building is kept
apart from solving so a problem can be inspected and tested without a solver.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Objective:
    """½ xᵀ P x + qᵀ x, P: (n, n) symmetric positive semidefinite, q: (n,)."""

    P: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class Constraint:
    """l ≤ A x ≤ u, A: (m, n); l, u: (m,), ±inf allowed; l = u for an equality."""

    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    name: str = ""


@dataclass(frozen=True)
class Bounds:
    """lb ≤ x ≤ ub, each (n,)."""

    lower: np.ndarray
    upper: np.ndarray
    name: str = ""


@dataclass(frozen=True)
class QPProblem:
    """A stacked problem: ½ xᵀPx + qᵀx subject to l ≤ Ax ≤ u and lb ≤ x ≤ ub."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    def violation(self, x: np.ndarray) -> float:
        """The largest amount by which ``x`` breaks a constraint or bound (0 when feasible)."""
        ax = self.A @ x
        parts = [self.lower - ax, ax - self.upper, self.lb - x, x - self.ub]
        return float(max(0.0, *(np.max(p, initial=0.0) for p in parts)))

    def cost(self, x: np.ndarray) -> float:
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def feasible_bounds(self) -> bool:
        """False when some bound interval is empty, so no solver can succeed."""
        return bool(np.all(self.lb <= self.ub) and np.all(self.lower <= self.upper))


def stack(n: int, objectives: Sequence[Objective], constraints: Sequence[Constraint | Bounds]) -> QPProblem:
    """Sum the objectives, concatenate the constraint rows and intersect the bounds."""
    P = np.zeros((n, n))
    q = np.zeros(n)
    for o in objectives:
        P += o.P
        q += o.q
    rows = [c for c in constraints if isinstance(c, Constraint)]
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    for c in constraints:
        if isinstance(c, Bounds):
            lb = np.maximum(lb, c.lower)
            ub = np.minimum(ub, c.upper)
    if rows:
        A = np.concatenate([c.A for c in rows], axis=0)
        lower = np.concatenate([c.lower for c in rows])
        upper = np.concatenate([c.upper for c in rows])
    else:
        A, lower, upper = np.zeros((0, n)), np.zeros(0), np.zeros(0)
    return QPProblem(P=P, q=q, A=A, lower=lower, upper=upper, lb=lb, ub=ub)
