"""Timing of our LQR and LQ-game backward passes next to crocoddyl's DDP backward pass.

    python benchmarks/bench_trajopt.py              # backward passes (crocoddyl if importable)
    python benchmarks/bench_trajopt.py --youbot     # also iLQG / iDG iteration counts on the youBot

Our passes run with the default compiled backend (the numba kernels of
``gps_idg.maths.kernels``), checked against the readable reference backend (untimed: it is a
Python loop over problems and steps, written to be read). Problems are random
time-varying LQ problems (seeded) at three sizes: the peg (dX = 26, dU = 7,
T = 100), the youBot (dX = 6, dU = 4, T = 150) and the size crocoddyl was first measured at
(dX = 14, dU = 7, T = 100); the game adds dV = dU disturbance inputs. Each timing is the best over
``--repeats`` rounds of the mean over ``--calls`` calls, ours and crocoddyl's interleaved so that
both see the same machine load, with BLAS limited to one thread, in CPU time of the calling
thread (the goal's figure) and in wall time. crocoddyl (the optional
``bench`` extra: ``pip install crocoddyl==3.2.1 pin==4.0.0 libpinocchio==4.0.0``) solves the
same problem with ActionModelLQR / ShootingProblem / SolverDDP; we time ``backwardPass`` after
``calcDiff`` on a feasible candidate, and check its gains against ours.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg.maths.idg import game_backward
from gps_idg.maths.lqr import lqr_backward

SIZES = {  # name: (dX, dU, T)
    "peg": (26, 7, 100),
    "youbot": (6, 4, 150),
    "croc-ref": (14, 7, 100),
}
BATCH = 32


@dataclasses.dataclass(frozen=True)
class Problem:
    """A batch of random LQ problems (and games) of one size."""

    Fm: np.ndarray
    """[B, T, dX, dX+dU] dynamics."""
    fv: np.ndarray
    """[B, T, dX] offsets."""
    Cm: np.ndarray
    """[B, T, dXU, dXU] cost Hessians (PD)."""
    cv: np.ndarray
    """[B, T, dXU] cost gradients."""
    Fg: np.ndarray
    """[B, T, dX, dX+dU+dV] game dynamics (dV = dU)."""
    Cg: np.ndarray
    """[B, T, dZ, dZ] game cost (-gamma I on the v block)."""
    cg: np.ndarray
    """[B, T, dZ] game cost gradients."""


def random_problem(rng: np.random.Generator, B: int, dX: int, dU: int, T: int,
                   gamma: float = 50.0) -> Problem:
    n = dX + dU
    Fm = rng.normal(size=(B, T, dX, n)) * 0.05
    Fm[..., :dX] += np.eye(dX)
    Fm[..., dX:] *= 2.0
    fv = rng.normal(size=(B, T, dX)) * 0.1
    W = rng.normal(size=(B, T, n, n))
    Cm = W @ np.swapaxes(W, -1, -2) / n + 0.1 * np.eye(n)
    cv = rng.normal(size=(B, T, n))
    E = rng.normal(size=(B, T, dX, dU)) * 0.05
    Fg = np.concatenate([Fm, E], axis=-1)
    Cg = np.zeros((B, T, n + dU, n + dU))
    Cg[..., :n, :n] = Cm
    Cg[..., n:, n:] = -gamma * np.eye(dU)
    cg = np.concatenate([cv, np.zeros((B, T, dU))], axis=-1)
    return Problem(Fm, fv, Cm, cv, Fg, Cg, cg)


def crocoddyl_solver(p: Problem, i: int):
    """crocoddyl SolverDDP on problem i, derivatives computed, ready for backwardPass."""
    import crocoddyl

    _, T, dX, n = p.Fm.shape
    dU = n - dX
    models = []
    for t in range(T):
        C = p.Cm[i, t]
        models.append(crocoddyl.ActionModelLQR(
            np.ascontiguousarray(p.Fm[i, t, :, :dX]), np.ascontiguousarray(p.Fm[i, t, :, dX:]),
            C[:dX, :dX].copy(), C[dX:, dX:].copy(), C[:dX, dX:].copy(), p.fv[i, t].copy(),
            p.cv[i, t, :dX].copy(), p.cv[i, t, dX:].copy()))
    terminal = crocoddyl.ActionModelLQR(
        np.eye(dX), np.zeros((dX, dU)), np.zeros((dX, dX)), np.eye(dU), np.zeros((dX, dU)),
        np.zeros(dX), np.zeros(dX), np.zeros(dU))
    problem = crocoddyl.ShootingProblem(np.zeros(dX), models, terminal)
    solver = crocoddyl.SolverDDP(problem)
    us = [np.zeros(dU)] * T
    solver.setCandidate(problem.rollout(us), us, True)
    solver.preg = 0.0
    solver.dreg = 0.0
    solver.calcDiff()
    solver.backwardPass()
    return solver


def best_time(fns: dict, calls: int, repeats: int) -> dict:
    """Best over repeats of the mean time per call (seconds) of each fn, interleaved: a dict of
    (CPU time of this thread, wall time) pairs, each the best of its own kind."""
    best = {k: [np.inf, np.inf] for k in fns}
    for fn in fns.values():
        fn()  # warm up
    for _ in range(repeats):
        for k, fn in fns.items():
            c0, w0 = time.thread_time(), time.perf_counter()
            for _ in range(calls):
                fn()
            best[k][0] = min(best[k][0], (time.thread_time() - c0) / calls)
            best[k][1] = min(best[k][1], (time.perf_counter() - w0) / calls)
    return {k: tuple(v) for k, v in best.items()}


def bench_backward(calls: int, repeats: int) -> None:
    t0 = time.perf_counter()
    tiny = random_problem(np.random.default_rng(1), 8, 3, 2, 4)
    for B in (1, 8):  # both kernel layouts
        lqr_backward(tiny.Fm[:B], tiny.fv[:B], tiny.Cm[:B], tiny.cv[:B])
        game_backward(tiny.Fg[:B], tiny.fv[:B], tiny.Cg[:B], tiny.cg[:B], 2)
    print(f"compiled kernels ready in {time.perf_counter() - t0:.1f} s "
          "(compiled on first use, then loaded from numba's on-disk cache)")
    try:
        import crocoddyl  # noqa: F401
        have_croc = True
    except ImportError:
        have_croc = False
        print("crocoddyl not importable: our timings only (pip install '.[bench]')")
    rng = np.random.default_rng(0)
    rows = []
    for name, (dX, dU, T) in SIZES.items():
        p = random_problem(rng, BATCH, dX, dU, T)
        one = {f: getattr(p, f)[0] for f in ("Fm", "fv", "Cm", "cv", "Fg", "Cg", "cg")}
        lq_check = lqr_backward(p.Fm, p.fv, p.Cm, p.cv)
        game_check = game_backward(p.Fg, p.fv, p.Cg, p.cg, dU)
        assert lq_check.pd_ok.all() and game_check.bounded_all.all()
        fns = {
            "lqr_1": lambda: lqr_backward(one["Fm"], one["fv"], one["Cm"], one["cv"]),
            "lqr_32": lambda: lqr_backward(p.Fm, p.fv, p.Cm, p.cv),
            "game_1": lambda: game_backward(one["Fg"], one["fv"], one["Cg"], one["cg"], dU),
            "game_32": lambda: game_backward(p.Fg, p.fv, p.Cg, p.cg, dU),
        }
        ref = lqr_backward(p.Fm, p.fv, p.Cm, p.cv, backend="reference")
        gref = game_backward(p.Fg, p.fv, p.Cg, p.cg, dU, backend="reference")
        backends = (f"compiled vs reference: max |K| diff {np.abs(lq_check.K - ref.K).max():.1e}, "
                    f"game {np.abs(game_check.K - gref.K).max():.1e}")
        agree = ""
        if have_croc:
            solver = crocoddyl_solver(p, 0)
            K_err = max(np.abs(np.asarray(solver.K[t]) + lq_check.K[0, t]).max() for t in range(T))
            V_err = np.abs(np.asarray(solver.Vxx[0]) - lq_check.Vxx[0, 0]).max()
            agree = f"crocoddyl agreement: max |K| diff {K_err:.1e}, |Vxx_0| diff {V_err:.1e}"
            fns["croc_1"] = solver.backwardPass
        with threadpool_limits(1):
            t = best_time(fns, calls, repeats)
        rows.append((name, dX, dU, T, t, agree + "; " + backends if agree else backends))

    print(f"\nbackward passes, ms of CPU time (this thread) per problem (a batch of {BATCH} divided by "
          f"{BATCH}); best of {repeats} x {calls} calls, 1 BLAS thread; compiled backend. The goal "
          "(every pass at most 1.0x crocoddyl's single-problem pass) is judged on CPU time.")
    passes = ("lqr_1", "lqr_32", "game_1", "game_32")
    head = (f"{'size':9s} {'dX':>3s} {'dU':>3s} {'T':>4s} | " + " ".join(f"{k:>7s}" for k in passes)
            + f" | {'croc 1':>7s} | " + " ".join(f"{k + '/croc':>12s}" for k in passes)
            + " | wall-time ratios")
    print(head)
    print("-" * len(head))
    for name, dX, dU, T, t, agree in rows:
        cpu = {k: v[0] * 1e3 / (BATCH if k.endswith("_32") else 1) for k, v in t.items()}
        wall = {k: v[1] * 1e3 / (BATCH if k.endswith("_32") else 1) for k, v in t.items()}
        croc, croc_wall = cpu.get("croc_1"), wall.get("croc_1")
        ratio = (" ".join(f"{cpu[k] / croc:12.2f}" for k in passes) if croc
                 else " ".join(f"{'-':>12s}" for k in passes))
        ratio_wall = (" ".join(f"{wall[k] / croc_wall:.2f}" for k in passes) if croc else "-")
        croc_s = f"{croc:7.3f}" if croc else f"{'-':>7s}"
        print(f"{name:9s} {dX:3d} {dU:3d} {T:4d} | " + " ".join(f"{cpu[k]:7.3f}" for k in passes)
              + f" | {croc_s} | {ratio} | {ratio_wall}")
    for name, *_, agree in rows:
        print(f"  {name}: {agree}")


def bench_youbot(gammas: tuple[float, ...]) -> None:
    """iLQG / iDG iteration counts on the youBot task (costs of youbot_cost.youbot_cost)."""
    from gps_idg import envs
    from gps_idg.maths.youbot_cost import youbot_cost
    from gps_idg.maths.ilqg import (
        Model,
        TrajOptConfig,
        idg,
        ilqg,
        initial_disturbance,
        lq_expansion,
    )

    def first_within(env, res):
        for i, (xs, _, _) in enumerate(res.history):
            if env.metrics(xs)["distance"] < 0.1:
                return i
        return None

    print("\nyouBot: iterations to converge (tol_rel 1e-4) / first iteration within 0.1 m / "
          "final distance (m) / backward-pass failures / saddle at the end")
    for condition in (0, 1):
        env = envs.make("youbot", condition=condition)
        model = Model.from_env(env)
        us0 = np.zeros((env.T, env.dU))
        v0 = initial_disturbance(np.random.default_rng(condition), env.T, env.dV, variance=0.02)
        for schedule in ("tassa", "paper"):
            cfg = TrajOptConfig(schedule=schedule, tol_rel=1e-4, max_iter=60, keep_history=True,
                                mu_init=1.0, c_accept=0.5)  # the paper's rho0 and c
            t0 = time.perf_counter()
            r = ilqg(model, youbot_cost(env.goal), env.x0, us0, config=cfg)
            print(f"  condition {condition} {schedule:5s} iLQG        : {r.iterations:3d} / "
                  f"{first_within(env, r)} / {env.metrics(r.xs)['distance']:.3f} / "
                  f"{r.backward_failures} ({time.perf_counter() - t0:.1f} s)")
            if schedule == "tassa":
                base = r
            for g in gammas:
                t0 = time.perf_counter()
                r = idg(model, youbot_cost(env.goal, g), env.x0, us0, v0, config=cfg)
                print(f"  condition {condition} {schedule:5s} iDG g={g:<5g}: {r.iterations:3d} / "
                      f"{first_within(env, r)} / {env.metrics(r.xs)['distance']:.3f} / "
                      f"{r.backward_failures} / {bool(r.saddle.all())} "
                      f"({time.perf_counter() - t0:.1f} s)")
        # Critical gamma of the linearised game around the iLQG solution (v = 0).
        zeros_v = np.zeros((env.T, env.dV))
        grid = np.geomspace(1e-3, 1e3, 61)
        ok = []
        for g in grid:
            Fm, Cm, cv, fin = lq_expansion(model, youbot_cost(env.goal, g), base.xs, base.us,
                                           zeros_v, True)
            res = game_backward(Fm, np.zeros((env.T, env.dX)), Cm, cv, env.dU,
                                Vxx_final=fin.lxx, Vx_final=fin.lx)
            ok.append(bool(res.bounded_all))
        first = int(np.argmax(ok)) if any(ok) else None
        crit = ("none below 1e3" if first is None
                else f"{grid[max(first - 1, 0)]:.3g} .. {grid[first]:.3g}")
        print(f"  condition {condition}: critical gamma of the LQ game around the iLQG "
              f"solution: {crit}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=5, help="calls per timing round")
    ap.add_argument("--repeats", type=int, default=7, help="timing rounds (best is kept)")
    ap.add_argument("--youbot", action="store_true", help="also run iLQG / iDG on the youBot")
    ap.add_argument("--gammas", type=float, nargs="*", default=[10.0, 5.0, 3.0, 1.5, 0.65, 0.1],
                    help="gammas of the youBot iDG runs")
    args = ap.parse_args()
    bench_backward(args.calls, args.repeats)
    if args.youbot:
        bench_youbot(tuple(args.gammas))


if __name__ == "__main__":
    main()
