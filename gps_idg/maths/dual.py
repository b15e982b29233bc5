"""The dual search on eta of the KL-constrained steps (``cstep``, ``game_cstep``).

Both steps minimise a cost under a KL bound epsilon to a reference controller through the
Lagrange multiplier eta: for a given eta the Lagrangian is an LQ problem (single-player) or an LQ
game (robust GPS) whose solution has some KL to the reference, and the search moves eta until
that KL is within ``tolerance`` of epsilon. This module owns everything about eta: the bracket
[lo, hi] per entry, raising eta where the backward pass is not positive definite, the 10x steps
and geometric bisection, the landing rules on min_eta / max_eta, the slope probe of a KL(eta)
that can rise again (the game), and the result flags. What a pass at a given eta is, it asks of
an ``Oracle``: the step's backward pass and its KL. docs/gps.md ("Dual search on eta") gives the
rules as implemented.

Notation: B entries (flattened batch: conditions), b a subset of them (``idx`` [b] flat indices).
This module is pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = [
    "ConditionStepError",
    "NonPositiveDefiniteError",
    "Oracle",
    "DualResult",
    "dual_search",
    "store_rows",
]

_RTOL = 1e-12  # relative tolerance of "eta is at min_eta / max_eta"
_ETA_RTOL = 1e-3  # relative width of a bracket [lo, hi] with a blocked hi at which the search stops
_PROBE = 1e-4  # relative step of eta of the slope probe of KL(eta)

Rows = dict[str, np.ndarray]
"""Named arrays [b, ...] of a few entries: the gains of passes, or what a step returns of them."""


class ConditionStepError(ValueError):
    """A C-step that failed for one condition (flat batch index) at an eta; picklable across
    worker processes. Subclasses say what failed in `describe`."""

    def __init__(self, condition: int, eta: float):
        self.condition = condition
        self.eta = eta
        super().__init__(self.describe(condition, eta))

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return f"C-step failed for condition {condition} at eta = {eta:.3g}"

    def __reduce__(self):
        return (type(self), (self.condition, self.eta))


class NonPositiveDefiniteError(ConditionStepError):
    """Q~_uu stayed non positive definite for every eta up to the bound."""

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return (f"C-step: Q_uu is not positive definite for condition {condition} even at "
                f"eta = {eta:.3g} (the bound max_eta is reached); check that the fitted dynamics "
                "and the cost are reasonably well conditioned")


class Oracle(Protocol):
    """One KL-constrained problem as the search sees it: passes at given etas, and their KL."""

    def solve(self, idx: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray, Rows]:
        """Backward passes of entries idx [b] at multipliers eta [b].

        Returns (u_fail [b]: Q~_uu not positive definite, the search raises eta; v_fail [b]: no
        solution at this eta that raising eta cures (the game's unbounded adversary; all False for
        the single-player step); the gains of the other rows, arrays [number of them, ...], in
        the order of idx).
        """

    def evaluate(self, idx: np.ndarray, gains: Rows) -> tuple[np.ndarray, Rows]:
        """(KL [b] to the reference, the rows a step returns) of solved passes of entries idx [b]."""


@dataclass(frozen=True, eq=False)
class DualResult:
    """Outcome of ``dual_search`` over B entries."""

    eta: np.ndarray
    """[B] the search's last eta: that of its last pass where it stopped, the next eta it would
    have tried where max_iterations ran out."""
    solution_eta: np.ndarray
    """[B] eta of the stored solution (nan where ``solved`` is False)."""
    kl: np.ndarray
    """[B] KL of the stored solution (nan where ``solved`` is False)."""
    solution: Rows
    """The rows ``Oracle.evaluate`` returned for the last solved pass of each entry, [B, ...]
    (unset where ``solved`` is False; empty if no entry was solved)."""
    solved: np.ndarray
    """[B] bool: a pass of this entry was solved (False only where v_fail at every eta tried)."""
    iterations: np.ndarray
    """[B] int: passes of the search (a slope probe and PD retries not counted)."""
    converged: np.ndarray
    """[B] bool: |KL - epsilon| < tolerance * epsilon, or the constraint is inactive."""
    inactive: np.ndarray
    """[B] bool: accepted with KL < epsilon at the smallest admissible eta (min_eta, or an eta
    raised for positive definiteness)."""
    unbounded_eta: np.ndarray
    """[B] smallest eta with v_fail (inf if never)."""


def store_rows(store: Rows, idx: np.ndarray, rows: Rows, size: int) -> None:
    """store[name][idx] = rows[name] for each name, allocating store[name] [size, ...] on first use."""
    for name, a in rows.items():
        if name not in store:
            store[name] = np.empty((size,) + a.shape[1:])
        store[name][idx] = a


def _solve_raising(oracle: Oracle, idx: np.ndarray, eta_req: np.ndarray, config: Any
                   ) -> tuple[Rows, np.ndarray, np.ndarray, np.ndarray]:
    """Passes of entries idx [b] at eta_req [b], raising eta where Q~_uu is not positive definite.

    eta <- eta_req + delta with delta = del0, 2 del0, 4 del0, ... until the pass is positive
    definite (``NonPositiveDefiniteError`` once eta reaches max_eta). Returns (gains [b, ...],
    unset on v_fail rows; eta used [b]; raised [b]; v_fail [b]).
    """
    n = idx.size
    eta_i = eta_req.copy()
    delta = np.full(n, config.del0)
    raised = np.zeros(n, dtype=bool)
    v_fail = np.zeros(n, dtype=bool)
    gains: Rows = {}
    todo = np.arange(n)
    while True:
        u_bad, v_bad, rows = oracle.solve(idx[todo], eta_i[todo])
        store_rows(gains, todo[~u_bad & ~v_bad], rows, n)
        v_fail[todo[v_bad]] = True
        todo = todo[u_bad]
        if todo.size == 0:
            return gains, eta_i, raised, v_fail
        eta_i[todo] = eta_req[todo] + delta[todo]
        delta[todo] *= 2.0
        raised[todo] = True
        over = todo[eta_i[todo] >= config.max_eta]
        if over.size:
            raise NonPositiveDefiniteError(int(idx[over[0]]), float(eta_i[over[0]]))


def _rising(oracle: Oracle, idx: np.ndarray, eta: np.ndarray, kl: np.ndarray,
            unbounded_eta: np.ndarray, config: Any) -> np.ndarray:
    """[b] bool: KL(eta) of entries idx does not fall at eta [b] (KL there kl [b] > epsilon).

    A probe pass at eta (1 + 1e-4): rising if its KL is not smaller or it has v_fail (which
    lowers unbounded_eta [B] in place).
    """
    gains, eta_p, _, v_fail = _solve_raising(oracle, idx, eta * (1 + _PROBE), config)
    unbounded_eta[idx[v_fail]] = np.minimum(unbounded_eta[idx[v_fail]], eta_p[v_fail])
    kl_p = np.full(idx.size, np.inf)
    ok = ~v_fail
    if ok.any():
        kl_p[ok] = oracle.evaluate(idx[ok], {name: a[ok] for name, a in gains.items()})[0]
    return kl_p >= kl


def _next_eta(lo: np.ndarray, hi: np.ndarray, small: np.ndarray, config: Any) -> np.ndarray:
    """eta too big (small): max(sqrt(lo hi), 0.1 hi), else min(sqrt(lo hi), 10 lo); an
    unbracketed step that would pass min_eta (max_eta) lands on it."""
    geom = np.sqrt(lo * hi)
    down = np.maximum(geom, 0.1 * hi)
    down = np.where((lo <= config.min_eta) & (0.1 * hi <= config.min_eta), config.min_eta, down)
    up = np.minimum(geom, 10.0 * lo)
    up = np.where((hi >= config.max_eta) & (10.0 * lo >= config.max_eta), config.max_eta, up)
    return np.where(small, down, up)


def dual_search(oracle: Oracle, epsilon: np.ndarray, eta0: np.ndarray, config: Any,
                probe_slope: bool = False) -> DualResult:
    """The dual search on eta of B entries at once; each keeps its own bracket and stops on its own.

    Per iteration, for the entries still searching (con = KL - epsilon):

    1. passes at eta (``Oracle.solve``), eta raised for positive definiteness (del0, 2 del0, ...);
    2. a solved pass's KL and rows (``Oracle.evaluate``) are stored; converged when
       |con| < tolerance epsilon; inactive when con < 0 at min_eta or at a raised eta; given up
       when con > 0 at max_eta;
    3. with ``probe_slope`` (KL(eta) may rise again: the game), con > 0 below max_eta is tested
       for a rising KL(eta) (``_rising``);
    4. eta too big (con < 0, rising, or v_fail): hi = eta; too small: lo = eta; ``_next_eta``;
    5. stopped without convergence where v_fail happens at min_eta or at a raised eta, or where
       the bracket closes (hi < lo (1 + 1e-3)) against a hi that is rising or v_fail.

    epsilon [B] (> 0, else ValueError) and eta0 [B] (clipped to [min_eta, max_eta]) are per
    entry; config has min_eta, max_eta, del0, tolerance, max_iterations (``cstep.CStepConfig``).
    Raises NonPositiveDefiniteError where Q~_uu is not positive definite up to max_eta.
    """
    B = epsilon.size
    if np.any(~(epsilon > 0)):
        raise ValueError(f"epsilon must be positive, got {epsilon}")
    eta = np.clip(eta0, config.min_eta, config.max_eta)
    lo, hi = np.full(B, config.min_eta), np.full(B, config.max_eta)
    hi_blocked = np.zeros(B, dtype=bool)  # hi is v_fail or on the rising branch of KL(eta)
    done, converged, inactive, solved = (np.zeros(B, dtype=bool) for _ in range(4))
    iterations = np.zeros(B, dtype=int)
    unbounded_eta = np.full(B, np.inf)
    kl, solution_eta = np.full(B, np.nan), np.full(B, np.nan)
    solution: Rows = {}
    for _ in range(config.max_iterations):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        gains, eta_used, raised, v_fail = _solve_raising(oracle, idx, eta[idx], config)
        iterations[idx] += 1
        eta[idx] = eta_used
        unbounded_eta[idx[v_fail]] = np.minimum(unbounded_eta[idx[v_fail]], eta_used[v_fail])
        good = ~v_fail
        con = np.zeros(idx.size)
        if good.any():
            g = idx[good]
            kl_g, rows = oracle.evaluate(g, {name: a[good] for name, a in gains.items()})
            store_rows(solution, g, rows, B)
            kl[g], solution_eta[g], solved[g] = kl_g, eta_used[good], True
            con[good] = kl_g - epsilon[g]
        ok = good & (np.abs(con) < config.tolerance * epsilon[idx])
        too_big = good & (con < 0)
        at_min = eta_used <= config.min_eta * (1 + _RTOL)
        at_max = eta_used >= config.max_eta * (1 - _RTOL)
        rising = np.zeros(idx.size, dtype=bool)
        amb = np.flatnonzero(good & ~ok & (con > 0) & ~at_max) if probe_slope else np.empty(0, int)
        if amb.size:
            rising[amb] = _rising(oracle, idx[amb], eta_used[amb], kl[idx[amb]], unbounded_eta, config)
        small = v_fail | too_big | rising  # eta too big, or no admissible eta above it
        inact = too_big & ~ok & (at_min | raised)
        stuck = good & ~ok & ~small & at_max
        give_up = v_fail & (at_min | raised)
        lo_i = np.where(small, lo[idx], eta_used)
        hi_i = np.where(small, eta_used, hi[idx])
        blocked_i = np.where(small, v_fail | rising, hi_blocked[idx])
        # Bracket closed against a blocked hi with KL > epsilon at lo: no solvable eta meets the
        # bound; the last pass sits at the smallest KL found.
        limited = ~ok & blocked_i & (hi_i <= lo_i * (1 + _ETA_RTOL)) & solved[idx]
        finished = ok | inact | stuck | give_up | limited
        converged[idx[ok | inact]] = True
        inactive[idx[inact]] = True
        done[idx[finished]] = True
        keep = ~finished
        lo[idx[keep]], hi[idx[keep]], hi_blocked[idx[keep]] = lo_i[keep], hi_i[keep], blocked_i[keep]
        eta[idx[keep]] = _next_eta(lo_i, hi_i, small, config)[keep]
    return DualResult(eta=eta, solution_eta=solution_eta, kl=kl, solution=solution, solved=solved,
                      iterations=iterations, converged=converged, inactive=inactive,
                      unbounded_eta=unbounded_eta)
