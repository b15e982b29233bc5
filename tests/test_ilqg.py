"""iLQG and iDG on LQ problems (one exact step), a pendulum swing-up and the youBot task."""

import dataclasses

import numpy as np
import pytest

from gps_idg.maths.action_costs import DisturbancePenalty, TorqueCost
from gps_idg.maths.costs import CostSum, TrajectoryCost
from gps_idg.maths.idg import game_backward
from gps_idg.maths.ilqg import (
    Model,
    TrajOptConfig,
    fd_linearize,
    idg,
    ilqg,
    initial_disturbance,
    lq_expansion,
    rollout,
)
from gps_idg.maths.lqr import lqr_backward
from gps_idg.maths.state_costs import StateQuadraticCost

DT, G, DAMPING = 0.05, 9.81, 0.1  # (s), (m/s^2), (1/s); unit mass and length


def pendulum_step(x, u, v=None):
    """Semi-implicit Euler pendulum, theta = 0 hanging down; v adds to the torque."""
    tau = u[0] + (0.0 if v is None else v[0])
    w = x[1] + DT * (tau - G * np.sin(x[0]) - DAMPING * x[1])
    return np.array([x[0] + DT * w, w])


def pendulum_linearize(xs, us, vs):
    T = us.shape[0]
    dfdx, dfdu = np.zeros((T, 2, 2)), np.zeros((T, 2, 1))
    dw_dth, dw_dw = -DT * G * np.cos(xs[:, 0]), 1.0 - DT * DAMPING
    dfdx[:, 1, 0], dfdx[:, 1, 1] = dw_dth, dw_dw
    dfdx[:, 0, 0], dfdx[:, 0, 1] = 1.0 + DT * dw_dth, DT * dw_dw
    dfdu[:, 1, 0], dfdu[:, 0, 0] = DT, DT * DT
    return dfdx, dfdu, (dfdu.copy() if vs is not None else None)


PENDULUM = Model(pendulum_step, pendulum_linearize)
UP = np.array([np.pi, 0.0])
T_PEND = 60


def pendulum_cost(gamma=None):
    run = [("torque", TorqueCost(1e-2), 1.0),
           ("state", StateQuadraticCost(UP, wx=np.array([1.0, 0.1])), 1.0)]
    if gamma is not None:
        run.append(("disturbance", DisturbancePenalty(gamma), 1.0))
    final = CostSum(("final", StateQuadraticCost(UP, wx=np.array([100.0, 10.0])), 1.0))
    return TrajectoryCost(CostSum(*run), final)


def test_fd_linearize_matches_analytic():
    rng = np.random.default_rng(0)
    xs, us, vs = rng.normal(size=(5, 2)), rng.normal(size=(5, 1)), rng.normal(size=(5, 1))
    for a, b in zip(pendulum_linearize(xs, us, vs), fd_linearize(pendulum_step)(xs, us, vs)):
        np.testing.assert_allclose(a, b, atol=1e-8)


def linear_model(A, B, E=None):
    def step(x, u, v=None):
        return A @ x + B @ u + (0.0 if v is None else E @ v)

    def linearize(xs, us, vs):
        T = us.shape[0]
        return (np.broadcast_to(A, (T,) + A.shape), np.broadcast_to(B, (T,) + B.shape),
                None if vs is None else np.broadcast_to(E, (T,) + E.shape))

    return Model(step, linearize)


def lq_setup(rng, T=20, dX=3, dU=2, dV=2):
    A = np.eye(dX) + 0.1 * rng.normal(size=(dX, dX))
    B = 0.3 * rng.normal(size=(dX, dU))
    E = 0.1 * rng.normal(size=(dX, dV))
    target = rng.normal(size=dX)
    return A, B, E, target


def test_ilqg_solves_lq_problem_in_one_step():
    rng = np.random.default_rng(1)
    A, B, E, target = lq_setup(rng)
    T, dX, dU = 20, 3, 2
    cost = TrajectoryCost(CostSum(("x", StateQuadraticCost(target, wx=1.0), 1.0),
                                  ("u", TorqueCost(0.5), 1.0)),
                          CostSum(("xf", StateQuadraticCost(target, wx=5.0), 1.0)))
    x0 = rng.normal(size=dX)
    res = ilqg(linear_model(A, B), cost, x0, np.zeros((T, dU)),
               config=TrajOptConfig(mu_init=0.0, tol_grad=1e-9))
    assert res.converged and res.accepted == 1 and res.alpha[0] == 1.0
    # Optimal cost from the absolute-coordinate LQR: 0.5 x'Qx - x'Q target + const terms.
    n = dX + dU
    Cm = np.zeros((T, n, n))
    Cm[:, :dX, :dX], Cm[:, dX:, dX:] = np.eye(dX), 0.5 * np.eye(dU)
    cv = np.zeros((T, n))
    cv[:, :dX] = -target
    lqr = lqr_backward(np.broadcast_to(np.c_[A, B], (T, dX, n)), np.zeros((T, dX)), Cm, cv,
                       Vxx_final=5.0 * np.eye(dX), Vx_final=-5.0 * target)
    const = 0.5 * target @ target * T + 2.5 * target @ target
    J_opt = 0.5 * x0 @ lqr.Vxx[0] @ x0 + x0 @ lqr.Vx[0] + lqr.Vc[0] + const
    np.testing.assert_allclose(res.cost[-1], J_opt, rtol=1e-10)
    np.testing.assert_allclose(res.K, lqr.K, atol=1e-10)


def test_idg_solves_lq_game_in_one_step():
    rng = np.random.default_rng(2)
    A, B, E, target = lq_setup(rng)
    T, dX, dU, dV = 20, 3, 2, 2
    cost = TrajectoryCost(CostSum(("x", StateQuadraticCost(target, wx=1.0), 1.0),
                                  ("u", TorqueCost(0.5), 1.0), ("v", DisturbancePenalty(3.0), 1.0)),
                          CostSum(("xf", StateQuadraticCost(target, wx=5.0), 1.0)))
    x0 = rng.normal(size=dX)
    res = idg(linear_model(A, B, E), cost, x0, np.zeros((T, dU)), np.zeros((T, dV)),
              config=TrajOptConfig(mu_init=0.0, tol_grad=1e-9))
    assert res.converged and res.accepted == 1 and res.saddle.all()
    dZ = dX + dU + dV
    Cm = np.zeros((T, dZ, dZ))
    Cm[:, :dX, :dX], Cm[:, dX:dX + dU, dX:dX + dU] = np.eye(dX), 0.5 * np.eye(dU)
    Cm[:, dX + dU:, dX + dU:] = -3.0 * np.eye(dV)
    cv = np.zeros((T, dZ))
    cv[:, :dX] = -target
    game = game_backward(np.broadcast_to(np.c_[A, B, E], (T, dX, dZ)), np.zeros((T, dX)), Cm, cv,
                         dU, Vxx_final=5.0 * np.eye(dX), Vx_final=-5.0 * target)
    const = 0.5 * target @ target * T + 2.5 * target @ target
    J_saddle = 0.5 * x0 @ game.Vxx[0] @ x0 + x0 @ game.Vx[0] + game.Vc[0] + const
    np.testing.assert_allclose(res.cost[-1], J_saddle, rtol=1e-10)
    np.testing.assert_allclose(res.K, game.Ku, atol=1e-10)
    np.testing.assert_allclose(res.Kv, game.Kv, atol=1e-10)


@pytest.mark.parametrize("schedule", ["tassa", "paper"])
def test_ilqg_pendulum_swing_up(schedule):
    res = ilqg(PENDULUM, pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)),
               config=TrajOptConfig(schedule=schedule, tol_rel=1e-6))
    assert res.converged, res.reason
    assert abs(res.xs[-1, 0] - np.pi) < 0.01 and abs(res.xs[-1, 1]) < 0.05
    assert res.iterations <= 15 and res.iterations == len(res.cost) - 1 == len(res.mu)
    assert np.all(np.diff(res.cost) <= 1e-12)  # iLQG never accepts an increase
    np.testing.assert_allclose(rollout(PENDULUM, np.zeros(2), res.us), res.xs)


def test_a_step_the_model_refuses_rejects_the_candidate():
    """A model that refuses some line-search candidates' steps (a NaN next state, as
    Model.from_env gives where an environment's step_state raises PhysicsError): those candidates
    are rejected and the solver goes on, never accepting a trajectory the model refused."""
    free = ilqg(PENDULUM, pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)), config=TrajOptConfig(tol_rel=1e-6))
    limit = 0.95 * np.abs(free.xs[:, 1]).max()  # the free optimum is out of bounds
    refused = [0]

    def step(x, u, v=None):
        nxt = pendulum_step(x, u, v)
        if abs(nxt[1]) > limit:
            refused[0] += 1
            return np.full(2, np.nan)
        return nxt

    res = ilqg(Model(step, pendulum_linearize), pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)),
               config=TrajOptConfig(tol_rel=1e-6))
    assert refused[0] > 0 and np.all(np.isfinite(res.cost))
    assert np.abs(res.xs[:, 1]).max() <= limit
    assert res.cost[-1] >= free.cost[-1] and np.all(np.diff(res.cost) <= 1e-12)
    assert abs(res.xs[-1, 0] - np.pi) < 0.1


def test_an_error_a_model_step_raises_propagates():
    """The solver takes no exception for a refused step: a RuntimeError (or a FloatingPointError)
    from a buggy model at a line-search candidate propagates instead of rejecting the candidate."""
    for error in (RuntimeError, FloatingPointError):
        def step(x, u, v=None):
            if abs(u[0]) > 0.0:  # every candidate after the initial (zero) controls
                raise error("a bug in the model")
            return pendulum_step(x, u, v)

        with pytest.raises(error, match="a bug in the model"):
            ilqg(Model(step, pendulum_linearize), pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)))


def test_a_step_the_model_refuses_at_the_initial_trajectory_raises():
    """A NaN state on the initial trajectory (nothing to fall back to) is a ValueError."""
    def step(x, u, v=None):
        return np.full(2, np.nan)

    with pytest.raises(ValueError, match="initial trajectory has a non-finite state"):
        ilqg(Model(step, pendulum_linearize), pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)))


def test_model_from_env_turns_physics_error_into_a_nan_state():
    """Model.from_env: where step_state raises the environment's PhysicsError (a huge disturbance
    diverges the simulation) the step is an all-NaN state; otherwise step_state's own state."""
    from gps_idg import envs

    env = envs.make("youbot")
    model = Model.from_env(env)
    u, v = np.zeros(env.dU), np.full(env.dV, 1e12)
    with pytest.raises(env.PhysicsError):
        env.step_state(env.x0, u, v)
    refused = model.step(env.x0, u, v)
    assert refused.shape == (env.dX,) and np.isnan(refused).all()
    np.testing.assert_array_equal(model.step(env.x0, u, None), env.step_state(env.x0, u))


@pytest.mark.parametrize("schedule", ["tassa", "paper"])
def test_idg_pendulum_swing_up_is_a_local_saddle(schedule):
    gamma = 0.1
    cost = pendulum_cost(gamma)
    v0 = initial_disturbance(np.random.default_rng(3), T_PEND, 1)
    res = idg(PENDULUM, cost, np.zeros(2), np.zeros((T_PEND, 1)), v0,
              config=TrajOptConfig(schedule=schedule, tol_rel=1e-8))
    assert res.converged, res.reason
    assert res.saddle.all()
    assert abs(res.xs[-1, 0] - np.pi) < 0.01 and res.iterations <= 20
    assert np.abs(res.vs).max() > 0.1  # the adversary does act

    def J(du=None, dv=None):
        """Cost with u (or v) on its feedback law around the saddle and the other perturbed."""
        x, us, vs = np.zeros(2), np.empty((T_PEND, 1)), np.empty((T_PEND, 1))
        xs = [x]
        for t in range(T_PEND):
            dx = x - res.xs[t]
            us[t] = res.us[t] + res.K[t] @ dx + (0.0 if du is None else du[t])
            vs[t] = res.vs[t] + res.Kv[t] @ dx + (0.0 if dv is None else dv[t])
            x = pendulum_step(x, us[t], vs[t])
            xs.append(x)
        return cost.total(np.array(xs), us, vs)

    J_star = J()
    np.testing.assert_allclose(J_star, res.cost[-1], rtol=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(4):
        d = 0.2 * rng.normal(size=(T_PEND, 1))
        assert J(dv=d) < J_star < J(du=d)


def test_idg_flags_gamma_below_critical():
    res = idg(PENDULUM, pendulum_cost(1e-3), np.zeros(2), np.zeros((T_PEND, 1)),
              np.zeros((T_PEND, 1)), config=TrajOptConfig(max_iter=5))
    assert not res.saddle.all()


def scalar_game(gamma, x0):
    """x_1 = x_0 + u + v over one step, J = 0.25 u^2 - 0.5 gamma v^2 + 0.5 x_1^2: Q_uu = 1.5,
    Q_vv = 1 - gamma (no saddle for gamma < 1), Q_uv = 1; x0 = 0 is a stationary point."""
    one = np.eye(1)
    cost = TrajectoryCost(CostSum(("u", TorqueCost(0.5), 1.0), ("v", DisturbancePenalty(gamma), 1.0)),
                          CostSum(("xf", StateQuadraticCost(np.zeros(1), wx=1.0), 1.0)))
    return linear_model(one, one, one), cost, np.array([x0]), np.zeros((1, 1)), np.zeros((1, 1))


@pytest.mark.parametrize("schedule", ["tassa", "paper"])
def test_idg_without_a_saddle_is_not_converged(schedule):
    """Q_vv = +0.05: the regularised passes (mu_v > 0.05) solve the game and the iteration meets
    its tolerance, but the game has no saddle, so iDG does not report convergence."""
    model, cost, x0, us0, vs0 = scalar_game(0.95, 1.0)
    res = idg(model, cost, x0, us0, vs0, config=TrajOptConfig(schedule=schedule))
    assert res.reason.startswith("relative change of J below tol_rel")
    assert res.saddle.tolist() == [False] and not res.converged
    assert "no saddle" in res.reason
    assert np.all(res.mu > 0.05)  # every accepted pass was regularised past Q_vv


def _lq_problem(game):
    rng = np.random.default_rng(2 if game else 1)
    A, B, E, target = lq_setup(rng)
    T, dX, dU, dV = 20, 3, 2, 2
    run = [("x", StateQuadraticCost(target, wx=1.0), 1.0), ("u", TorqueCost(0.5), 1.0)]
    if game:
        run.append(("v", DisturbancePenalty(3.0), 1.0))
    cost = TrajectoryCost(CostSum(*run), CostSum(("xf", StateQuadraticCost(target, wx=5.0), 1.0)))
    x0 = rng.normal(size=dX)
    dZ = dX + dU + (dV if game else 0)
    Cm = np.zeros((T, dZ, dZ))
    Cm[:, :dX, :dX], Cm[:, dX:dX + dU, dX:dX + dU] = np.eye(dX), 0.5 * np.eye(dU)
    cv = np.zeros((T, dZ))
    cv[:, :dX] = -target
    if game:
        Cm[:, dX + dU:, dX + dU:] = -3.0 * np.eye(dV)
        exact = game_backward(np.broadcast_to(np.c_[A, B, E], (T, dX, dZ)), np.zeros((T, dX)), Cm,
                              cv, dU, Vxx_final=5.0 * np.eye(dX), Vx_final=-5.0 * target)
    else:
        exact = lqr_backward(np.broadcast_to(np.c_[A, B], (T, dX, dZ)), np.zeros((T, dX)), Cm, cv,
                             Vxx_final=5.0 * np.eye(dX), Vx_final=-5.0 * target)
    const = 0.5 * target @ target * T + 2.5 * target @ target
    J_opt = 0.5 * x0 @ exact.Vxx[0] @ x0 + x0 @ exact.Vx[0] + exact.Vc[0] + const
    model = linear_model(A, B, E if game else None)
    return model, cost, x0, np.zeros((T, dU)), (np.zeros((T, dV)) if game else None), J_opt


@pytest.mark.parametrize("schedule", ["tassa", "paper"])
@pytest.mark.parametrize("game", [False, True])
def test_feedforward_stop_needs_a_small_regulariser(schedule, game):
    """At mu = 1e10 the feedforward of the first pass is below tol_grad only because of mu. The
    solvers go on until mu < mu_stop and stop at the optimum (LQ: the LQR / game value)."""
    model, cost, x0, us0, vs0, J_opt = _lq_problem(game)
    cfg = TrajOptConfig(schedule=schedule, mu_init=1e10, tol_rel=0.0)
    res = (idg(model, cost, x0, us0, vs0, config=cfg) if game
           else ilqg(model, cost, x0, us0, config=cfg))
    assert res.converged and res.reason == "feedforward below tol_grad"
    assert res.mu[-1] < cfg.mu_stop and res.iterations > 5
    np.testing.assert_allclose(res.cost[-1], J_opt, rtol=1e-9)
    first = (idg(model, cost, x0, us0, vs0, config=dataclasses.replace(cfg, max_iter=1)) if game
             else ilqg(model, cost, x0, us0, config=dataclasses.replace(cfg, max_iter=1)))
    gnorm = np.abs(np.concatenate([first.backward.ku, first.backward.kv], axis=-1) if game
                   else first.backward.k).max(axis=-1).mean()
    assert gnorm < cfg.tol_grad  # the first, heavily regularised feedforward was "small"


def expected_schedule(cfg, threshold, iterations):
    """The regulariser of each iteration and the failed passes, from the rules of the ilqg module
    docstring, when a backward pass fails exactly while mu <= threshold and every line search
    accepts."""
    mu, delta, failures, mus = cfg.mu_init, 1.0, 0, []
    for _ in range(iterations):
        while not mu > threshold:
            failures += 1
            if cfg.schedule == "tassa":
                delta = max(cfg.delta0, delta * cfg.delta0)
                mu = max(cfg.mu_min, mu * delta)
            else:
                mu = max(cfg.mu_min, mu * cfg.paper_increase)
        mus.append(mu)
        if cfg.schedule == "tassa":
            delta = min(1.0 / cfg.delta0, delta / cfg.delta0)
            mu = mu * delta if mu * delta > cfg.mu_min else 0.0
        else:
            mu = max(cfg.mu_min, mu * cfg.paper_decrease)
    return np.array(mus), failures


@pytest.mark.parametrize("schedule", ["tassa", "paper"])
@pytest.mark.parametrize("gamma, mu_init", [(0.95, 1e-3), (1.0 - 1.5e-6, 0.0), (1.0 - 1.5e-6, 1.0)])
def test_regularisation_schedule_sequence(schedule, gamma, mu_init):
    """A game sitting at its stationary point with Q_vv = 1 - gamma > 0: every pass with
    mu <= Q_vv fails (the regularised v block is not negative definite), every other one gives a
    zero step that the line search accepts. The first passes fail (mu_init <= Q_vv), or mu falls
    to Q_vv over consecutive accepted steps (mu_init = 1), and the regulariser follows the
    schedule exactly: each iteration's mu and the number of failed passes, through the floor
    mu_min and (tassa) the drop to 0."""
    model, cost, x0, us0, vs0 = scalar_game(gamma, 0.0)
    cfg = TrajOptConfig(schedule=schedule, mu_init=mu_init, tol_rel=0.0, tol_grad=0.0, max_iter=12)
    Fm, Cm, cv, fin = lq_expansion(model, cost, rollout(model, x0, us0, vs0), us0, vs0, True)
    Q_vv = float(game_backward(Fm, np.zeros((1, 1)), Cm, cv, 1, Vxx_final=fin.lxx,
                               Vx_final=fin.lx).Qtt[0, 2, 2])
    assert Q_vv == pytest.approx(1.0 - gamma, rel=1e-9) and Q_vv > 0
    res = idg(model, cost, x0, us0, vs0, config=cfg)
    mus, failures = expected_schedule(cfg, Q_vv, cfg.max_iter)
    assert failures > 0 and res.backward_failures == failures
    np.testing.assert_array_equal(res.alpha, 1.0)
    np.testing.assert_allclose(res.mu, mus, rtol=1e-14, atol=0)
    assert not res.converged and res.saddle.tolist() == [False]


def youbot_runs(condition, gammas, schedule="paper"):
    """iLQG and iDG on the youBot task: (env, ilqg result, {gamma: idg result})."""
    from gps_idg import envs
    from gps_idg.maths.youbot_cost import youbot_cost

    env = envs.make("youbot", condition=condition)
    model = Model.from_env(env)
    cfg = TrajOptConfig(schedule=schedule, tol_rel=1e-4, max_iter=40, keep_history=True)
    us0 = np.zeros((env.T, env.dU))
    plain = ilqg(model, youbot_cost(env.goal), env.x0, us0, config=cfg)
    # The paper's N(0, 2 I) initial disturbance pushes our 48 kg base tens of metres away;
    # variance 0.02 (N m)^2 keeps the initial trajectory in the task's region (docs/idg.md).
    v0 = initial_disturbance(np.random.default_rng(condition), env.T, env.dV, variance=0.02)
    games = {g: idg(model, youbot_cost(env.goal, g), env.x0, us0, v0, config=cfg) for g in gammas}
    return env, plain, games


def first_within(env, res, radius=0.1):
    """First iteration whose trajectory ends within radius of the goal (None if never)."""
    for i, (xs, _, _) in enumerate(res.history):
        if env.metrics(xs)["distance"] < radius:
            return i
    return None


@pytest.mark.parametrize("condition", [0, 1])
def test_youbot_reaches_goal(condition):
    env, plain, games = youbot_runs(condition, (1.5, 10.0))
    assert plain.converged and env.metrics(plain.xs)["success"]
    assert first_within(env, plain) <= 6
    for gamma, res in games.items():
        assert res.converged, (gamma, res.reason)
        assert env.metrics(res.xs)["success"], gamma
        assert res.saddle.all(), gamma
        assert first_within(env, res) <= 10
        assert np.abs(res.vs).max() > 1e-3  # the adversary acts


def test_default_settings_converge_faster_than_the_papers_and_the_callback_sees_each_iteration():
    """The solver's defaults (mu_init = 1e-6, crocoddyl's acceptance ratio 0.1) reach the
    pendulum's optimum in fewer iterations than the seed paper's rho0 = 1, c = 0.5 (which idg keeps
    as its default), and the callback is called once per iteration with its J."""
    import inspect

    seen = []
    fast = ilqg(PENDULUM, pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)),
                config=TrajOptConfig(tol_rel=1e-6), callback=lambda i, J: seen.append((i, J)))
    paper = ilqg(PENDULUM, pendulum_cost(), np.zeros(2), np.zeros((T_PEND, 1)),
                 config=TrajOptConfig(tol_rel=1e-6, mu_init=1.0, c_accept=0.5))
    assert fast.converged and paper.converged
    assert fast.cost[-1] == pytest.approx(paper.cost[-1], rel=1e-6)
    assert fast.iterations < paper.iterations
    assert [i for i, _ in seen] == list(range(1, fast.iterations + 1))
    np.testing.assert_allclose([J for _, J in seen], fast.cost[1:])
    game_default = inspect.signature(idg).parameters["config"].default
    assert (game_default.schedule, game_default.mu_init, game_default.c_accept) == ("paper", 1.0, 0.5)
