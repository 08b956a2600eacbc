"""The robot's belief over (beta, goal): the paper's joint Bayesian update with an HMM time update.

Measurement update (paper eq. belief_update, joint form of Sec. IV-C):
    b'(beta, g) = P(u | x; beta, g) b(beta, g) / sum_{beta', g'} P(u | x; beta', g') b(beta', g')
Time update (the paper's "uniform smoothing"), a Markov chain on the N = N_goal * N_beta
hypotheses with transition matrix T = (1 - epsilon) I + (epsilon / N) 1 1^T:
    b'' = T^T b' = (1 - epsilon) b' + epsilon / N.
T is row-stochastic, so mass is conserved, and every hypothesis keeps at least epsilon / N after a
time update: the belief never collapses onto one hypothesis, and evidence fades with age.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def hmm_transition(n: int, epsilon: float) -> NDArray[np.float64]:
    """The time update's transition matrix T[i, j] = P(next = j | now = i)."""
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    return (1.0 - epsilon) * np.eye(n) + (epsilon / n) * np.ones((n, n))


def time_update(b: NDArray[np.float64], epsilon: float) -> NDArray[np.float64]:
    """b'' = T^T b for T = hmm_transition(b.size, epsilon), in O(N)."""
    return (1.0 - epsilon) * b + epsilon / b.size


def measurement_update(b: NDArray[np.float64], loglik: NDArray[np.float64]) -> NDArray[np.float64]:
    """Bayes: b' ∝ b * exp(loglik), computed stably (loglik shifted by its maximum)."""
    if b.shape != loglik.shape:
        raise ValueError(f"belief {b.shape} and likelihood {loglik.shape} shapes differ")
    if not np.all(np.isfinite(loglik)):
        raise ValueError("log-likelihood must be finite")
    post = b * np.exp(loglik - loglik.max())
    total = post.sum()
    if not total > 0:
        raise ValueError("belief update lost all mass (prior zero where the evidence is)")
    return post / total


class Belief:
    """P(goal, beta): an array of shape (N_goal, N_beta) that sums to one."""

    def __init__(
        self,
        betas: tuple[float, ...],
        n_goals: int,
        beta_prior: tuple[float, ...] | None = None,
    ) -> None:
        self.betas = np.asarray(betas, dtype=np.float64)
        pb = np.ones(len(betas)) if beta_prior is None else np.asarray(beta_prior, dtype=float)
        pb = pb / pb.sum()
        self._beta_prior = pb
        self.probs = np.outer(np.full(n_goals, 1.0 / n_goals), pb)
        self._check()

    def _check(self) -> None:
        s = self.probs.sum()
        if not (np.all(self.probs >= 0) and abs(s - 1.0) < 1e-9):
            raise ArithmeticError(f"belief not normalised: sums to {s}")

    def time_update(self, epsilon: float) -> None:
        self.probs = time_update(self.probs.ravel(), epsilon).reshape(self.probs.shape)
        self._check()

    def measurement_update(self, loglik: NDArray[np.float64]) -> None:
        self.probs = measurement_update(self.probs, loglik)
        self._check()

    def add_goal(self, mass: float) -> None:
        """A goal hypothesis joins the set (Sec. III-C: the joint update over the extended goal
        set): it takes ``mass`` of the belief, spread over beta as the prior is, and the others
        keep theirs scaled by 1 - mass.  Appended as the last row."""
        if not 0.0 < mass < 1.0:
            raise ValueError(f"a new goal's mass must be in (0, 1), got {mass}")
        row = mass * self._beta_prior
        self.probs = np.vstack([(1.0 - mass) * self.probs, row[None, :]])
        self._check()

    def drop_goal(self, row: int) -> None:
        """Forget goal hypothesis ``row``; the others are renormalised (Bayes: conditioning on
        "not that goal")."""
        if not 0 <= row < self.probs.shape[0] or self.probs.shape[0] < 2:
            raise ValueError(f"cannot drop goal row {row} of {self.probs.shape[0]}")
        kept = np.delete(self.probs, row, axis=0)
        total = kept.sum()
        if not total > 0:
            raise ValueError("dropping the goal would leave no belief mass")
        self.probs = kept / total
        self._check()

    def beta_marginal(self) -> NDArray[np.float64]:
        return self.probs.sum(axis=0)

    def goal_marginal(self) -> NDArray[np.float64]:
        return self.probs.sum(axis=1)

    def mean_log_beta(self) -> float:
        """E[log beta] under the belief: the one-number summary of model confidence."""
        return float(self.beta_marginal() @ np.log(self.betas))
