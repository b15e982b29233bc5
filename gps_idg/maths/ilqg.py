"""Iterative trajectory optimisation on a model with derivatives: iLQG and the minimax iDG.

The model interface (``Model``, ``fd_linearize``, ``rollout``) lives in ``gps_idg.maths.model``
and is re-exported here.

Notation:

=================  ======================  ==================================================
symbol             shape                   meaning
=================  ======================  ==================================================
xs                 [T+1, dX]               nominal states x_0 .. x_T
us, vs             [T, dU], [T, dV]        nominal controls (minimiser) and disturbances
dfdx, dfdu, dfdv   [T, dX, dX|dU|dV]       dynamics Jacobians along the nominal trajectory
K, k               [T, dU, dX], [T, dU]    u player's feedback and feedforward (delta form)
Kv, kv             [T, dV, dX], [T, dV]    v player's (iDG)
J                  float                   total cost sum_t l_t(x_t, u_t, v_t) + l_T(x_T)
mu                 float                   regulariser: +mu on Q_uu, -mu on Q_vv
=================  ======================  ==================================================

Each iteration linearises the dynamics and expands the cost to second order around the nominal
trajectory; the backward pass (``lqr.lqr_backward`` or, for the game, ``idg.game_backward``) runs
in delta coordinates (fv = 0, cv = [lx; lu]; the final cost enters as the terminal value). The
forward pass rolls out the real model with

    u_hat_t = u_t + alpha k_t  + K_t  (x_hat_t - x_t)
    v_hat_t = v_t + alpha kv_t + Kv_t (x_hat_t - x_t)      (iDG only)

for alpha in ``alphas`` (backtracking, largest first), and accepts the first step whose actual
over expected change of J, z = (J_hat - J) / (alpha dJ0 + alpha^2 dJ1), exceeds ``c_accept``
(the backward pass's ``dJ``; for the game it includes the u-v cross term that the seed paper
omits). A candidate is rejected where an action exceeds 1e8 in magnitude, a next state is not
finite (how a model reports a step it refuses) or J_hat is not finite. A failed backward pass
(Q_uu + mu I not PD; for the game, the regularised solve of ``GameResult.solved`` failing) or a
failed line search increases mu; an accepted step decreases it. Schedules:

- ``tassa`` (Tassa, Erez & Todorov 2012): increase delta <- max(delta0, delta delta0),
  mu <- max(mu_min, mu delta); decrease delta <- min(1/delta0, delta / delta0),
  mu <- mu delta, or 0 when that falls below mu_min.
- ``paper`` (seed paper): increase mu <- 1.1 mu, decrease mu <- 0.09 mu (floored at mu_min),
  starting from mu = rho0 = 1.

The iteration stops (converged) when an accepted step changes J by less than ``tol_rel`` |J|,
or when the feedforward is small, mean_t max_i |k_t,i| / (|u_t,i| + 1) < ``tol_grad`` (both
players' feedforward for iDG), while the regulariser is small too, mu < ``mu_stop`` (Tassa's
rule: at a large mu the feedforward is small because of mu, not because the trajectory is
stationary). It stops unconverged at ``max_iter`` or when mu exceeds ``mu_max``. iDG counts as
converged only if the unregularised game at the final trajectory has its saddle point at every
step (``TrajOptResult.saddle``): a regularised pass solves games without one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from gps_idg.maths.costs import TrajectoryCost
from gps_idg.maths.idg import GameResult, game_backward
from gps_idg.maths.lqr import LQRResult, lqr_backward
from gps_idg.maths.model import Model, fd_linearize, rollout
from gps_idg.errors import require

__all__ = ["Model", "TrajOptConfig", "TrajOptResult", "ilqg", "idg", "rollout", "fd_linearize",
           "initial_disturbance", "lq_expansion"]

_DIVERGED = 1e8  # actions of larger magnitude (or NaN) end a line-search rollout as diverged


def initial_disturbance(
    rng: np.random.Generator, T: int, dV: int, variance: float = 2.0, smooth: float = 2.0
) -> np.ndarray:
    """The seed paper's initial adversary schedule: Gaussian-filtered N(0, variance I) noise.

    White noise [T, dV] is filtered along time with a Gaussian kernel of ``smooth`` steps
    (standard deviation) and rescaled per channel to the given variance.
    """
    w = rng.standard_normal((T, dV))
    if smooth > 0:
        from scipy.ndimage import gaussian_filter1d  # scipy: imported where it runs

        w = gaussian_filter1d(w, smooth, axis=0, mode="nearest")
        w = w / np.maximum(w.std(axis=0, keepdims=True), 1e-12)
    return np.sqrt(variance) * w


@dataclasses.dataclass(frozen=True)
class TrajOptConfig:
    """Settings of ``ilqg`` and ``idg``."""

    max_iter: int = 100
    """Maximum number of iterations (each: one backward pass that succeeds plus a line search)."""
    tol_rel: float = 1e-7
    """Stop when an accepted step changes J by less than tol_rel * |J|."""
    tol_grad: float = 1e-5
    """Stop when mean_t max_i |k_t,i| / (|u_t,i| + 1) falls below this (with mu < mu_stop)."""
    alphas: tuple[float, ...] = tuple(float(a) for a in 10.0 ** np.linspace(0.0, -3.0, 11))
    """Line-search step sizes, tried in order (backtracking)."""
    c_accept: float = 0.1
    """Accept a step when actual / expected change of J exceeds this (crocoddyl's DDP: 0.1; the
    seed paper: 0.5, which rejects more of the long steps that reduce J)."""
    schedule: Literal["tassa", "paper"] = "tassa"
    """Regularisation schedule (module docstring)."""
    mu_init: float = 1e-6
    """Initial regulariser (Tassa's mu_min). From the seed paper's rho0 = 1 (with c = 0.5) iLQG on
    the peg stops at J = 26.3 where DDP reaches -4.63 (docs/idg.md)."""
    mu_min: float = 1e-6
    """Smallest nonzero regulariser."""
    mu_max: float = 1e10
    """Give up when the regulariser exceeds this."""
    mu_stop: float = 1e-5
    """The tol_grad stop needs mu below this (Tassa's value); larger mu shrink the feedforward."""
    delta0: float = 2.0
    """Tassa schedule: minimal factor of change of mu."""
    paper_increase: float = 1.1
    """Paper schedule: factor on a failed backward pass or line search."""
    paper_decrease: float = 0.09
    """Paper schedule: factor on an accepted step."""
    keep_history: bool = False
    """Keep the accepted trajectories of every iteration in the result."""

    def __post_init__(self) -> None:
        require(self.max_iter >= 1, "max_iter", f"must be >= 1, got {self.max_iter}")
        require(self.tol_rel >= 0, "tol_rel", f"must be >= 0, got {self.tol_rel}")
        require(self.tol_grad >= 0, "tol_grad", f"must be >= 0, got {self.tol_grad}")
        require(len(self.alphas) > 0 and all(0 < a <= 1 for a in self.alphas), "alphas",
                f"must be one or more step sizes in (0, 1], got {self.alphas}")
        require(0 <= self.c_accept < 1, "c_accept", f"must lie in [0, 1), got {self.c_accept}")
        require(self.schedule in ("tassa", "paper"), "schedule",
                f"must be 'tassa' or 'paper', got {self.schedule!r}")
        require(self.mu_min > 0, "mu_min", f"must be > 0, got {self.mu_min}")
        require(self.mu_stop >= 0, "mu_stop", f"must be >= 0, got {self.mu_stop}")
        require(self.mu_max > self.mu_min, "mu_max", f"must be > mu_min ({self.mu_min}), got {self.mu_max}")
        require(0 <= self.mu_init <= self.mu_max, "mu_init",
                f"must lie in [0, mu_max = {self.mu_max}], got {self.mu_init}")
        require(self.delta0 > 1, "delta0", f"must be > 1, got {self.delta0}")
        require(self.paper_increase > 1, "paper_increase", f"must be > 1, got {self.paper_increase}")
        require(0 < self.paper_decrease < 1, "paper_decrease", f"must lie in (0, 1), got {self.paper_decrease}")


@dataclasses.dataclass(frozen=True)
class TrajOptResult:
    """Output of ``ilqg`` and ``idg``."""

    xs: np.ndarray
    """Final states [T+1, dX]."""
    us: np.ndarray
    """Final controls [T, dU]."""
    vs: np.ndarray | None
    """Final disturbances [T, dV] (fixed input for ilqg, the maximiser's for idg), or None."""
    K: np.ndarray
    """u feedback gains [T, dU, dX] around (xs, us): u = us_t + K_t (x - xs_t)."""
    Kv: np.ndarray | None
    """v feedback gains [T, dV, dX] (idg), or None."""
    backward: LQRResult | GameResult | None
    """The last successful backward pass (its k / ku, kv are the last feedforward terms)."""
    cost: np.ndarray
    """J after each iteration [iterations + 1] (index 0: the initial trajectory)."""
    iterations: int
    """Iterations run."""
    accepted: int
    """Iterations whose line search accepted a step."""
    mu: np.ndarray
    """Regulariser used by the accepted backward pass of each iteration [iterations]."""
    alpha: np.ndarray
    """Accepted step size per iteration [iterations] (0 where the line search failed)."""
    backward_failures: int
    """Backward passes rejected (not PD / no saddle) over the run."""
    converged: bool
    """A stopping tolerance was met (idg: and ``saddle`` holds at every step)."""
    reason: str
    """Why the iteration stopped."""
    saddle: np.ndarray | None = None
    """idg: [T] bool, the saddle condition (Q_uu > 0, Q_vv < 0) of the unregularised backward
    pass at the final trajectory; all True means a local saddle point of the game, any False
    that the adversary's local problem is unbounded there (gamma below critical), and then
    ``converged`` is False. None for ilqg."""
    history: tuple[tuple[np.ndarray, np.ndarray, np.ndarray | None], ...] = ()
    """(xs, us, vs) after each iteration, index 0 the initial one (``keep_history``)."""


class _Schedule:
    """Regulariser mu with the Tassa or paper update (module docstring)."""

    def __init__(self, cfg: TrajOptConfig):
        self.cfg = cfg
        self.mu = cfg.mu_init
        self.delta = 1.0

    @property
    def exhausted(self) -> bool:
        """mu has grown past ``mu_max``: the iteration gives up."""
        return self.mu > self.cfg.mu_max

    def increase(self) -> None:
        c = self.cfg
        if c.schedule == "tassa":
            self.delta = max(c.delta0, self.delta * c.delta0)
            self.mu = max(c.mu_min, self.mu * self.delta)
        else:
            self.mu = max(c.mu_min, self.mu * c.paper_increase)

    def decrease(self) -> None:
        c = self.cfg
        if c.schedule == "tassa":
            self.delta = min(1.0 / c.delta0, self.delta / c.delta0)
            self.mu = self.mu * self.delta if self.mu * self.delta > c.mu_min else 0.0
        else:
            self.mu = max(c.mu_min, self.mu * c.paper_decrease)


class _Log:
    """Per-iteration records of a run: J (index 0: the initial trajectory), mu, alpha and, with
    ``keep_history``, the trajectories (xs, us, vs)."""

    def __init__(self, J: float, trajectory: tuple, keep_history: bool,
                 callback: Callable[[int, float], None] | None = None):
        self.costs, self.mus, self.alphas = [J], [], []
        self.history = [trajectory] if keep_history else None
        self.callback = callback

    def iteration(self, mu: float, alpha: float, J: float, trajectory: tuple) -> None:
        """Record one iteration: its mu, accepted alpha (0: none) and resulting J and trajectory."""
        self.mus.append(mu)
        self.alphas.append(alpha)
        self.costs.append(J)
        if self.history is not None:
            self.history.append(trajectory)
        if self.callback is not None:
            self.callback(len(self.mus), J)


def lq_expansion(model: Model, cost: TrajectoryCost, xs: np.ndarray, us: np.ndarray, vs: np.ndarray | None,
                 game: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, Any]:
    """The LQ problem around a trajectory in delta coordinates (the backward passes' input).

    Returns (Fm [T, dX, dX+dW], Cm [T, dX+dW, dX+dW], cv [T, dX+dW], final derivatives at x_T),
    with w = u (``game`` False; v, if given, is a fixed input) or w = [u; v]; fv = 0.
    """
    dfdx, dfdu, dfdv = model.linearize(xs[:-1], us, vs)
    run, fin = cost(xs, us, vs)
    if not game:
        run = run.minimiser()
    Fm = np.concatenate([dfdx, dfdu] + ([dfdv] if game else []), axis=-1)
    top = np.concatenate([run.lxx, np.swapaxes(run.lux, -1, -2)], axis=-1)
    Cm = np.concatenate([top, np.concatenate([run.lux, run.luu], axis=-1)], axis=-2)
    cv = np.concatenate([run.lx, run.lu], axis=-1)
    return Fm, Cm, cv, fin


def _backward_pass(expansion: tuple, dU: int, game: bool,
                   sched: _Schedule) -> tuple[LQRResult | GameResult | None, int]:
    """The backward pass at ``sched.mu``, raising mu until it succeeds: (its result, or None once
    mu passed mu_max; the number of failed passes)."""
    Fm, Cm, cv, fin = expansion
    zero_fv = np.zeros(Fm.shape[:-1])
    failures = 0
    while True:
        if game:
            bw = game_backward(Fm, zero_fv, Cm, cv, dU, mu_u=sched.mu, mu_v=sched.mu,
                               Vxx_final=fin.lxx, Vx_final=fin.lx)
            ok = bool(bw.solved_all)  # the regularised solve; the saddle is checked at the end
        else:
            bw = lqr_backward(Fm, zero_fv, Cm, cv, reg=sched.mu, Vxx_final=fin.lxx, Vx_final=fin.lx)
            ok = bool(bw.pd_ok)
        if ok:
            return bw, failures
        failures += 1
        sched.increase()
        if sched.exhausted:
            return None, failures


def _gains(bw: LQRResult | GameResult, game: bool) -> tuple:
    """(Ku, ku, Kv, kv) of a backward pass (Kv, kv None for iLQG)."""
    return (bw.Ku, bw.ku, bw.Kv, bw.kv) if game else (bw.K, bw.k, None, None)


def _feedforward_size(ku: np.ndarray, kv: np.ndarray | None, us: np.ndarray,
                      vs: np.ndarray | None) -> float:
    """mean_t max_i |k_t,i| / (|w_t,i| + 1) over the optimised players' feedforward (kv None:
    u only)."""
    kk, ww = (ku, us) if kv is None else (np.concatenate([ku, kv], axis=-1),
                                          np.concatenate([us, vs], axis=-1))
    return float(np.mean(np.max(np.abs(kk) / (np.abs(ww) + 1.0), axis=-1)))


def _forward(model: Model, x0: np.ndarray, nominal: tuple, alpha: float, gains: tuple) -> tuple | None:
    """The closed-loop rollout of step size alpha (module docstring): (xs, us, vs), or None where
    an action diverged (or is NaN) or the model's next state is not finite."""
    xs, us, vs = nominal
    Ku, ku, Kv, kv = gains
    xn, un = np.empty_like(xs), np.empty_like(us)
    vn = None if vs is None else np.empty_like(vs)
    xn[0] = x0
    for t in range(us.shape[0]):
        dx = xn[t] - xs[t]
        un[t] = us[t] + alpha * ku[t] + Ku[t] @ dx
        if kv is not None:
            vn[t] = vs[t] + alpha * kv[t] + Kv[t] @ dx
        elif vs is not None:
            vn[t] = vs[t]
        if not (np.abs(un[t]).max() < _DIVERGED and (vn is None or np.abs(vn[t]).max() < _DIVERGED)):
            return None  # do not feed such actions to the model
        xn[t + 1] = model.step(xn[t], un[t], None if vn is None else vn[t])
        if not np.isfinite(xn[t + 1]).all():  # (the model refused the step)
            return None
    return xn, un, vn


def _line_search(model: Model, cost: TrajectoryCost, x0: np.ndarray, nominal: tuple, J: float,
                 bw: LQRResult | GameResult, game: bool, cfg: TrajOptConfig) -> tuple | None:
    """Backtracking over ``cfg.alphas``: the first accepted (alpha, (xs, us, vs), J), or None."""
    gains = _gains(bw, game)
    dJ0, dJ1 = bw.dJ.sum(axis=0)
    tiny = 1e-12 * (1.0 + abs(J))
    for alpha in cfg.alphas:
        candidate = _forward(model, x0, nominal, alpha, gains)
        if candidate is None:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            Jn = float(cost.total(*candidate))
        if not np.isfinite(Jn):
            continue
        expected = alpha * dJ0 + alpha**2 * dJ1
        actual = Jn - J
        # (a negligible expected change: iLQG accepts no increase, the game any change)
        ok = actual / expected > cfg.c_accept if abs(expected) > tiny else game or actual <= tiny
        if ok:
            return float(alpha), candidate, Jn
    return None


def _saddle(model: Model, cost: TrajectoryCost, xs: np.ndarray, us: np.ndarray,
            vs: np.ndarray) -> np.ndarray:
    """[T] bool: the saddle condition of the unregularised game at the trajectory (iDG)."""
    Fm, Cm, cv, fin = lq_expansion(model, cost, xs, us, vs, True)
    return game_backward(Fm, np.zeros(Fm.shape[:-1]), Cm, cv, us.shape[-1], Vxx_final=fin.lxx,
                         Vx_final=fin.lx).bounded


def _optimise(model: Model, cost: TrajectoryCost, x0: np.ndarray, us0: np.ndarray, vs0: np.ndarray | None,
              game: bool, cfg: TrajOptConfig, callback: Callable[[int, float], None] | None = None
              ) -> TrajOptResult:
    """The iteration of ``ilqg`` (``game`` False) and ``idg`` (module docstring)."""
    x0 = np.asarray(x0, dtype=float)
    us = np.array(us0, dtype=float)
    vs = None if vs0 is None else np.array(vs0, dtype=float)
    xs = rollout(model, x0, us, vs)
    J = float(cost.total(xs, us, vs)) if np.isfinite(xs).all() else np.nan
    if not np.isfinite(J):
        raise ValueError("the initial trajectory has a non-finite state (a step the model refused) or cost")
    sched, log = _Schedule(cfg), _Log(J, (xs, us, vs), cfg.keep_history, callback)
    backward: LQRResult | GameResult | None = None
    expansion, failures = None, 0
    converged, reason = False, "max_iter reached"
    while len(log.mus) < cfg.max_iter:
        if expansion is None:
            expansion = lq_expansion(model, cost, xs, us, vs, game)
        bw, failed = _backward_pass(expansion, us.shape[1], game, sched)
        failures += failed
        if bw is None:
            reason = "regulariser exceeded mu_max in the backward pass"
            break
        backward = bw
        _, ku, _, kv = _gains(bw, game)
        if _feedforward_size(ku, kv, us, vs) < cfg.tol_grad and sched.mu < cfg.mu_stop:
            log.iteration(sched.mu, 0.0, J, (xs, us, vs))
            converged, reason = True, "feedforward below tol_grad"
            break
        step = _line_search(model, cost, x0, (xs, us, vs), J, bw, game, cfg)
        if step is None:
            log.iteration(sched.mu, 0.0, J, (xs, us, vs))
            sched.increase()
            if sched.exhausted:
                reason = "regulariser exceeded mu_max in the line search"
                break
            continue
        alpha, (xs, us, vs), Jn = step
        log.iteration(sched.mu, alpha, Jn, (xs, us, vs))
        change, J, expansion = Jn - J, Jn, None
        sched.decrease()
        if abs(change) < cfg.tol_rel * abs(J):
            converged, reason = True, "relative change of J below tol_rel"
            break

    saddle = _saddle(model, cost, xs, us, vs) if game else None
    if converged and game and not saddle.all():
        converged = False
        reason += f"; no saddle at {int((~saddle).sum())} of {len(saddle)} steps of the final trajectory"
    T, dU, dX = us.shape[0], us.shape[1], x0.shape[0]
    if backward is None:
        K, Kv = np.zeros((T, dU, dX)), (np.zeros((T, vs.shape[1], dX)) if game else None)
    else:
        K, _, Kv, _ = _gains(backward, game)
    return TrajOptResult(
        xs=xs, us=us, vs=vs, K=K, Kv=Kv, backward=backward, cost=np.array(log.costs),
        iterations=len(log.mus), accepted=sum(a > 0.0 for a in log.alphas), mu=np.array(log.mus),
        alpha=np.array(log.alphas), backward_failures=failures, converged=converged,
        reason=reason, saddle=saddle, history=tuple(log.history or ()),
    )


def ilqg(model: Model, cost: TrajectoryCost, x0: np.ndarray, us0: np.ndarray, vs: np.ndarray | None = None,
         config: TrajOptConfig = TrajOptConfig(),
         callback: Callable[[int, float], None] | None = None) -> TrajOptResult:
    """iLQG (Tassa et al. 2012) from the initial controls us0 [T, dU].

    Args:
      model: dynamics and Jacobians. cost: running + final cost (its v terms, if any, see vs).
      x0: initial state [dX]. us0: initial controls [T, dU].
      vs: a fixed disturbance schedule [T, dV] fed to the model (not optimised), or None.
      config: TrajOptConfig.
      callback: called after every iteration with (iterations so far, J), e.g. for timing.
    """
    return _optimise(model, cost, x0, us0, vs, False, config, callback)


def idg(model: Model, cost: TrajectoryCost, x0: np.ndarray, us0: np.ndarray, vs0: np.ndarray,
        config: TrajOptConfig = TrajOptConfig(schedule="paper", mu_init=1.0, c_accept=0.5),
        callback: Callable[[int, float], None] | None = None) -> TrajOptResult:
    """Minimax iterative dynamic game: u minimises and v maximises the cost (module docstring).

    Args:
      model: dynamics and Jacobians with a disturbance input.
      cost: running + final cost whose running part includes the disturbance penalty
        (e.g. ``DisturbancePenalty(gamma)``); the v player maximises it.
      x0: initial state [dX]. us0, vs0: initial schedules [T, dU], [T, dV]
        (``initial_disturbance`` gives the paper's).
      config: TrajOptConfig (default: the paper's schedule, rho0 = 1 and c = 0.5).
      callback: called after every iteration with (iterations so far, J).
    """
    return _optimise(model, cost, x0, us0, np.asarray(vs0, dtype=float), True, config, callback)
