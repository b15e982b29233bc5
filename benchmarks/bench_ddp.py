"""iLQG against crocoddyl's DDP on the same MuJoCo model, cost, horizon and start.

    python benchmarks/bench_ddp.py                  # peg and youBot, our defaults
    python benchmarks/bench_ddp.py --mu-init 1 --c-accept 0.5    # the settings before issue 16
    python benchmarks/bench_ddp.py --alphas halving --mu-min 1e-9 --mu-init 1e-9   # crocoddyl's
    python benchmarks/bench_ddp.py --tasks peg --game-gamma 1e8 --fd-eps 1e-4 --fd-centered

Both solvers drive the same environment (``gps_idg.envs``): DDP (crocoddyl ``SolverDDP``, the
optional ``bench`` extra: ``pip install crocoddyl==3.2.1 pin==4.0.0 libpinocchio==4.0.0``) through
a Python ``ActionModelAbstract`` whose ``calc`` is the environment's ``step_state`` plus the task
cost and whose ``calcDiff`` is the environment's ``linearize`` (MuJoCo finite differences) plus the
cost's analytic derivatives, one node at a time as crocoddyl calls them; ours
(``gps_idg.maths.ilqg.ilqg``) through ``Model.from_env`` on whole trajectories. Tasks:

- peg: ``peg_insertion`` condition 0 (T = 100, dX = 26, dU = 7), the GPS task cost of
  ``experiments/peg_mdgps`` (torque + end-effector terms, the final-step term at x_T), from zero
  torques; ``--fd-eps`` and ``--fd-centered`` set the finite differences of its Jacobians, which
  both solvers use (docs/idg.md: near a contact they are not smooth);
- youBot: ``youbot`` goal 0 (T = 150, dX = 6, dU = 4), the running cost of
  ``experiments/youbot_ilqg``, from zero torques.

DDP runs to its own convergence (crocoddyl's defaults, ``maxiter`` iterations); its final cost J*
is the target. For each solver the benchmark prints the iterations and the CPU time (process
time, BLAS limited to one thread, so CPU and wall agree on an idle machine) until the cost first
comes within ``--rel-tol`` |J*| of J*, and the whole run's. The goal of issue 16 is judged on CPU
time: ours reaches J* in no more iterations and no more CPU time than DDP. The two solvers run
alternately ``--repeats`` times in one process and the best time of each is kept.

``--game-gamma G`` adds our iDG on the same task with the adversary's penalty -G g(v) in the
running cost, from zero disturbance, with the same solver settings: crocoddyl solves
minimisation problems only, so for the game the comparison is at a large G, where the
disturbance is nearly zero and the game's value approaches the minimisation's J* from above.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits


def peg_task(fd_eps: float = 1e-6, fd_centered: bool = False) -> tuple[Any, Any]:
    """The peg environment (condition 0, with the given finite differences for its Jacobians)
    and its GPS task cost."""
    from gps_idg import envs
    from gps_idg.tasks import TaskConfig, build_cost

    env = envs.make("peg_insertion", condition=0, fd_eps=fd_eps, fd_centered=fd_centered)
    return env, build_cost(TaskConfig(env="peg_insertion"), env)


def youbot_task() -> tuple[Any, Any]:
    """The youBot environment (goal 0) and the iLQG stage's running cost."""
    from gps_idg.stages.trajopt import TrajOptStageConfig
    from gps_idg.stages.trajopt_solve import goal_env, stage_cost

    cfg = TrajOptStageConfig(solver="ilqg", goals=(0,))
    env = goal_env(cfg, 0)
    return env, stage_cost(cfg, env.goal)


def crocoddyl_problem(env: Any, cost: Any):
    """A crocoddyl ShootingProblem whose nodes call the environment and the cost (module doc)."""
    import crocoddyl

    dX, dU = env.dX, env.dU

    class Node(crocoddyl.ActionModelAbstract):
        def __init__(self, terminal: bool):
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(dX), 0 if terminal else dU, 0)
            self.terminal = terminal

        def calc(self, data, x, u=None):
            if self.terminal or u is None:
                data.cost = float(cost.final(x[None], np.zeros((1, 0))).l[0])
                data.xnext = x
                return
            try:
                data.xnext = env.step_state(x, u, None)
            except env.PhysicsError:
                data.xnext = x
                data.cost = 1e30
                return
            data.cost = float(cost.running(x[None], u[None]).l[0])

        def calcDiff(self, data, x, u=None):
            if self.terminal or u is None:
                d = cost.final(x[None], np.zeros((1, 0))).final  # (the T axis of length 1 dropped)
                data.Lx = d.lx
                data.Lxx = d.lxx
                return
            lin = env.linearize(x[None], u[None], None)
            data.Fx = lin.dfdx_full[0]
            data.Fu = lin.dfdu_full[0]
            d = cost.running(x[None], u[None])
            data.Lx, data.Lu = d.lx[0], d.lu[0]
            data.Lxx, data.Luu, data.Lxu = d.lxx[0], d.luu[0], d.lux[0].T

    running = [Node(False) for _ in range(env.T)]
    return crocoddyl.ShootingProblem(np.asarray(env.x0, dtype=float), running, Node(True))


def run_ddp(env: Any, cost: Any, maxiter: int) -> dict:
    """DDP from zero torques: costs per iteration (index 0: the initial) and their CPU times."""
    import crocoddyl

    problem = crocoddyl_problem(env, cost)
    solver = crocoddyl.SolverDDP(problem)
    record = {"J": [], "cpu": []}

    class Recorder(crocoddyl.CallbackAbstract):
        def __init__(self):
            crocoddyl.CallbackAbstract.__init__(self)

        def __call__(self, s):
            record["J"].append(float(s.cost))
            record["cpu"].append(time.process_time())

    solver.setCallbacks([Recorder()])
    us0 = [np.zeros(env.dU)] * env.T
    xs0 = problem.rollout(us0)
    J0 = float(cost.total(np.array(xs0), np.array(us0)))
    start = time.process_time()
    solver.solve(xs0, us0, maxiter, True)
    total = time.process_time() - start
    return {"J": [J0] + record["J"], "cpu": [0.0] + [c - start for c in record["cpu"]], "total": total,
            "iterations": int(solver.iter) + 1}


def run_ours(env: Any, cost: Any, config: Any, game: bool = False) -> dict:
    """Our iLQG (or, with `game`, iDG from zero disturbance) from zero torques: costs per
    iteration and their CPU times."""
    from gps_idg.maths.ilqg import Model, idg, ilqg

    record = {"J": [], "cpu": []}

    def callback(iteration: int, J: float) -> None:
        record["J"].append(J)
        record["cpu"].append(time.process_time())

    model = Model.from_env(env)
    x0, us0 = np.asarray(env.x0, dtype=float), np.zeros((env.T, env.dU))
    start = time.process_time()
    if game:
        res = idg(model, cost, x0, us0, np.zeros((env.T, env.dV)), config=config, callback=callback)
    else:
        res = ilqg(model, cost, x0, us0, config=config, callback=callback)
    total = time.process_time() - start
    return {"J": [float(res.cost[0])] + record["J"], "cpu": [0.0] + [c - start for c in record["cpu"]],
            "total": total, "iterations": res.iterations, "reason": res.reason}


def game_cost(name: str, env: Any, cost: Any, gamma: float) -> Any:
    """The task cost with the adversary's penalty -gamma g(v) added to its running part (the
    peg: quadratic g with unit weights; the youBot: the stage's cosh penalty)."""
    from gps_idg.maths import costs
    from gps_idg.maths.action_costs import DisturbancePenalty

    if name == "youbot":
        from gps_idg.stages.trajopt import TrajOptStageConfig
        from gps_idg.stages.trajopt_solve import stage_cost

        return stage_cost(TrajOptStageConfig(solver="idg", goals=(0,)), env.goal, gamma)
    running = costs.CostSum(*cost.running.terms, ("disturbance", DisturbancePenalty(gamma), 1.0))
    return costs.TrajectoryCost(running=running, final=cost.final)


def reach(run: dict, target: float, tol: float) -> tuple[int | None, float | None]:
    """(first iteration whose J <= target + tol, its CPU time), or (None, None)."""
    for i, (J, cpu) in enumerate(zip(run["J"], run["cpu"])):
        if J <= target + tol:
            return i, cpu
    return None, None


def main() -> None:
    from gps_idg.maths.ilqg import TrajOptConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=["peg", "youbot"], choices=["peg", "youbot"])
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs of each solver (best time)")
    ap.add_argument("--maxiter", type=int, default=100, help="iteration limit of both solvers")
    ap.add_argument("--rel-tol", type=float, default=1e-3, help="'reached' means J <= J* + rel_tol |J*|")
    ap.add_argument("--mu-init", type=float, default=None, help="our initial regulariser (default: ours)")
    ap.add_argument("--c-accept", type=float, default=None, help="our acceptance ratio (default: ours)")
    ap.add_argument("--mu-min", type=float, default=None, help="our smallest nonzero regulariser (default: ours)")
    ap.add_argument("--alphas", choices=["ours", "halving"], default="ours",
                    help="our line search's step sizes: ours (10^linspace(0, -3, 11), the default) or "
                         "halving (1, 1/2, ..., 1/512: crocoddyl's)")
    ap.add_argument("--game-gamma", type=float, default=None,
                    help="also run iDG with this gamma (large: a weak adversary, so the game's value "
                         "approaches the minimisation's) with the same settings")
    ap.add_argument("--fd-eps", type=float, default=1e-6,
                    help="the peg's finite-difference step for the Jacobians of both solvers (the "
                         "environment's default 1e-6)")
    ap.add_argument("--fd-centered", action="store_true",
                    help="central instead of forward differences for the peg's Jacobians")
    args = ap.parse_args()
    overrides = {k: v for k, v in (("mu_init", args.mu_init), ("c_accept", args.c_accept),
                                   ("mu_min", args.mu_min)) if v is not None}
    if args.alphas == "halving":
        overrides["alphas"] = tuple(0.5**n for n in range(10))
    config = TrajOptConfig(max_iter=args.maxiter, tol_rel=1e-7, **overrides)
    print(f"our settings: mu_init {config.mu_init:g}, mu_min {config.mu_min:g}, c_accept {config.c_accept:g}, "
          f"schedule {config.schedule}, alphas {args.alphas}")
    for name in args.tasks:
        env, cost = peg_task(args.fd_eps, args.fd_centered) if name == "peg" else youbot_task()
        ddp, ours = [], []
        games = []
        with threadpool_limits(1):
            for _ in range(args.repeats):
                ddp.append(run_ddp(env, cost, args.maxiter))
                ours.append(run_ours(env, cost, config))
                if args.game_gamma is not None:
                    games.append(run_ours(env, game_cost(name, env, cost, args.game_gamma), config, game=True))
        target = ddp[0]["J"][-1]
        tol = args.rel_tol * abs(target)
        print(f"\n{name}: DDP's final cost J* = {target:.4f} (reached: within {tol:.2g})")
        rows = []
        solvers = [("crocoddyl DDP", ddp), ("gps_idg iLQG", ours)]
        if games:
            solvers.append((f"iDG g={args.game_gamma:g}", games))
        for label, runs in solvers:
            hits = [reach(r, target, tol) for r in runs]
            it = hits[0][0]
            cpu = min(h[1] for h in hits) if it is not None else None
            total = min(r["total"] for r in runs)
            rows.append((it, cpu))
            why = f" [{runs[0]['reason']}]" if "reason" in runs[0] else ""
            print(f"  {label:14s}: final J {runs[0]['J'][-1]:10.4f} after {runs[0]['iterations']:3d} iterations "
                  f"({total:.2f} s CPU); reaches J* at iteration "
                  f"{it if it is not None else 'never'}" + (f" after {cpu:.2f} s CPU" if cpu is not None else "") + why)
        (di, dc) = rows[0]
        for (label, _), (oi, oc) in zip(solvers[1:], rows[1:]):
            if oi is not None and di is not None:
                print(f"  {label} / DDP to J*: iterations {oi}/{di}, CPU time ratio {oc / max(dc, 1e-9):.2f}")
            else:
                print(f"  {label} never reaches DDP's final cost")


if __name__ == "__main__":
    main()
