"""The compiled backward passes (gps_idg.maths.kernels) against the readable reference.

Every case runs through the public ``lqr_backward`` / ``game_backward`` with both backends (the
compiled kernels and ``gps_idg.maths.reference``), in both kernel layouts (rows: small batches
or large states; lanes: batches of small problems), including padded lane groups, several
groups, failing factorisations in single lanes, regularisation, terminal values and batch axes.
"""

import numpy as np
import pytest

from gps_idg.maths import kernels
from gps_idg.maths.idg import game_backward
from gps_idg.maths.lqr import lqr_backward

LQR_FIELDS = ("K", "k", "Vxx", "Vx", "Quu_chol", "Linv_T", "pd", "Qtt", "Qt", "dJ", "Vc")
GAME_FIELDS = ("Ku", "ku", "Kv", "kv", "Vxx", "Vx", "u_ok", "v_ok", "Qtt", "dJ", "Vc")


def random_problem(rng, lead, T, dX, dW, game_dU=None, gamma=20.0):
    """Random LQ problem with PD cost; for a game (game_dU set) the last dW - dU inputs get
    -gamma I."""
    n = dX + dW
    Fm = rng.normal(size=lead + (T, dX, n)) * (0.6 / np.sqrt(n))
    Fm[..., :dX] += np.eye(dX)
    fv = rng.normal(size=lead + (T, dX)) * 0.1
    W = rng.normal(size=lead + (T, n, n))
    Cm = W @ np.swapaxes(W, -1, -2) / n + 0.1 * np.eye(n)
    cv = rng.normal(size=lead + (T, n))
    if game_dU is not None:
        o = dX + game_dU
        Cm[..., o:, :] = 0.0
        Cm[..., :, o:] = 0.0
        Cm[..., o:, o:] = -gamma * np.eye(n - o)
        cv[..., o:] = rng.normal(size=lead + (T, n - o)) * 0.1
    return Fm, fv, Cm, cv


def assert_same(a, b, fields, rtol=1e-10):
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            scale = max(1.0, float(np.abs(y).max()))
            np.testing.assert_allclose(x, y, rtol=0, atol=rtol * scale, err_msg=name)


@pytest.mark.parametrize("B, dX, dU", [(1, 3, 2), (5, 4, 3), (8, 6, 4), (33, 5, 2), (9, 13, 3),
                                       (3, 21, 4), (12, 22, 5), (2, 27, 3)])
@pytest.mark.parametrize("reg", [0.0, 0.3])
def test_lqr_compiled_matches_reference(B, dX, dU, reg):
    rng = np.random.default_rng(B * 100 + dX)
    Fm, fv, Cm, cv = random_problem(rng, (B,), 7, dX, dU)
    Vf = rng.normal(size=(dX, dX))
    kw = dict(reg=reg, Vxx_final=Vf @ Vf.T, Vx_final=rng.normal(size=dX))
    ref = lqr_backward(Fm, fv, Cm, cv, backend="reference", **kw)
    res = lqr_backward(Fm, fv, Cm, cv, **kw)
    assert ref.pd_ok.all()
    assert_same(res, ref, LQR_FIELDS)


@pytest.mark.parametrize("B, dX, dU, dV", [(1, 3, 2, 1), (6, 4, 2, 3), (8, 6, 4, 4),
                                           (35, 3, 1, 2), (9, 13, 2, 2), (2, 14, 3, 3),
                                           (10, 20, 2, 2), (1, 26, 3, 2)])
@pytest.mark.parametrize("mu", [0.0, 0.2])
def test_game_compiled_matches_reference(B, dX, dU, dV, mu):
    rng = np.random.default_rng(B * 100 + dX + 7)
    Fm, fv, Cm, cv = random_problem(rng, (B,), 6, dX, dU + dV, game_dU=dU, gamma=80.0)
    kw = dict(mu_u=mu, mu_v=1.5 * mu, Vxx_final=np.eye(dX), Vx_final=rng.normal(size=dX))
    ref = game_backward(Fm, fv, Cm, cv, dU, backend="reference", **kw)
    res = game_backward(Fm, fv, Cm, cv, dU, **kw)
    assert ref.bounded_all.all()
    assert_same(res, ref, GAME_FIELDS)


@pytest.mark.parametrize("B", [2, 16])  # rows and lanes
def test_failing_steps_are_masked_per_problem(B):
    """One problem with an indefinite Q_uu at one step, one with NaN input; the others are
    untouched. A NaN pivot fails, in the kernels and in the reference (numpy's LAPACK lets it
    through; the reference checks that the factor is finite)."""
    rng = np.random.default_rng(11)
    dX, dU, T = 4, 3, 6
    Fm, fv, Cm, cv = random_problem(rng, (B,), T, dX, dU)
    Cm[0, 3, dX:, dX:] = -50.0 * np.eye(dU)
    Fm[-1, 1, 0, 0] = np.nan
    ref = lqr_backward(Fm, fv, Cm, cv, backend="reference")
    res = lqr_backward(Fm, fv, Cm, cv)
    np.testing.assert_array_equal(res.pd, ref.pd)
    assert not res.pd[0, 3] and res.pd[0, 4]
    assert not res.pd[-1, 0] and res.pd[-1, 1:].all()  # NaN enters Q_uu only at t = 0
    assert res.pd_ok.sum() == B - 2
    np.testing.assert_array_equal(res.K[0, 3], 0.0)
    np.testing.assert_array_equal(res.Quu_chol[0, 3], np.eye(dU))
    good = res.pd_ok
    for name in ("K", "k", "Vxx", "Vx", "Quu_chol", "Linv_T"):
        np.testing.assert_allclose(getattr(res, name)[good], getattr(ref, name)[good],
                                   atol=1e-10, err_msg=name)
    # The indefinite step of problem 0: value of u = 0 there, and the same recursion before it.
    np.testing.assert_allclose(res.Vxx[0, :4], ref.Vxx[0, :4], atol=1e-10)
    # Reference rows: with only the failing problem and one good one, rows and lanes agree.
    small = lqr_backward(Fm[:2], fv[:2], Cm[:2], cv[:2])
    np.testing.assert_allclose(small.Vxx[0], res.Vxx[0], atol=1e-10)


@pytest.mark.parametrize("B", [3, 12])
def test_game_unbounded_problem_masked_alone(B):
    rng = np.random.default_rng(12)
    dX, dU, dV, T = 3, 2, 2, 8
    Fm, fv, Cm, cv = random_problem(rng, (B,), T, dX, dU + dV, game_dU=dU, gamma=30.0)
    Cm[1, :, dX + dU:, dX + dU:] = -1e-4 * np.eye(dV)  # adversary nearly free: unbounded
    ref = game_backward(Fm, fv, Cm, cv, dU, backend="reference")
    res = game_backward(Fm, fv, Cm, cv, dU)
    np.testing.assert_array_equal(res.u_ok, ref.u_ok)
    np.testing.assert_array_equal(res.v_ok, ref.v_ok)
    assert not res.bounded_all[1] and res.bounded_all[0] and res.bounded_all[2:].all()
    assert np.isfinite(res.Vxx).all()
    assert_same(res, ref, ("Ku", "ku", "Kv", "kv", "Vxx", "Vx"))


def test_result_does_not_depend_on_the_batch():
    """Within a layout, a problem's result is bit-identical whatever batch it is solved in."""
    rng = np.random.default_rng(13)
    Fm, fv, Cm, cv = random_problem(rng, (40,), 9, 5, 3)
    assert kernels.use_lanes(40, 5) and kernels.use_lanes(9, 5) and not kernels.use_lanes(3, 5)
    big = lqr_backward(Fm, fv, Cm, cv)  # two groups of 20 lanes
    mid = lqr_backward(Fm[17:26], fv[17:26], Cm[17:26], cv[17:26])  # one group of 9
    np.testing.assert_array_equal(big.K[17:26], mid.K)
    np.testing.assert_array_equal(big.Vxx[17:26], mid.Vxx)
    one = lqr_backward(Fm[20], fv[20], Cm[20], cv[20])
    few = lqr_backward(Fm[19:22], fv[19:22], Cm[19:22], cv[19:22])
    np.testing.assert_array_equal(few.K[1], one.K)
    np.testing.assert_allclose(one.K, big.K[20], rtol=0, atol=1e-12)


def test_batch_axes_and_broadcasting():
    rng = np.random.default_rng(14)
    Fm, fv, Cm, cv = random_problem(rng, (), 5, 3, 2)
    cv4 = rng.normal(size=(2, 4, 5, 5))
    res = lqr_backward(Fm, fv, Cm, cv4)  # Fm, fv, Cm broadcast over the (2, 4) batch
    ref = lqr_backward(np.broadcast_to(Fm, (2, 4) + Fm.shape), fv, Cm, cv4, backend="reference")
    assert res.K.shape == (2, 4, 5, 2, 3) and res.Vxx.shape == (2, 4, 6, 3, 3)
    assert_same(res, ref, ("K", "k", "Vxx", "Vx", "pd"))


def test_unknown_backend_is_an_error():
    rng = np.random.default_rng(15)
    Fm, fv, Cm, cv = random_problem(rng, (), 3, 2, 1)
    with pytest.raises(ValueError, match="backend"):
        lqr_backward(Fm, fv, Cm, cv, backend="torch")
    with pytest.raises(ValueError, match="backend"):
        game_backward(*random_problem(rng, (), 3, 2, 2, game_dU=1), 1, backend="c")


@pytest.mark.parametrize("B", [3, 12])  # rows and lanes
@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_failing_game_step_is_masked_per_problem(B, mu):
    """A game whose Q_uu is indefinite at one step (problem 0) and one whose Q_vv is positive at
    one step (problem 1), beyond what mu repairs: there the step's gains are zero, its value is
    that of u = v = 0, and the steps before it are the pass restarted from that value; the other
    problems are untouched, and both backends agree on all of it."""
    rng = np.random.default_rng(16)
    dX, dU, dV, T = 3, 2, 2, 8
    u, v = slice(dX, dX + dU), slice(dX + dU, dX + dU + dV)
    Fm, fv, Cm, cv = random_problem(rng, (B,), T, dX, dU + dV, game_dU=dU, gamma=30.0)
    Cm[0, 4, u, u] = -50.0 * np.eye(dU)
    Cm[1, 2, v, v] = 50.0 * np.eye(dV)
    kw = dict(mu_u=mu, mu_v=mu, Vxx_final=np.eye(dX), Vx_final=rng.normal(size=dX))
    ref = game_backward(Fm, fv, Cm, cv, dU, backend="reference", **kw)
    res = game_backward(Fm, fv, Cm, cv, dU, **kw)
    assert_same(res, ref, GAME_FIELDS + ("solved",))
    assert res.bounded_all.tolist() == [b > 1 for b in range(B)]
    assert not res.u_ok[0, 4] and not res.solved[0, 4] and res.solved[0, 5:].all()
    assert not res.v_ok[1, 2] and not res.solved[1, 2] and res.u_ok[1, 2] and res.solved[1, 3:].all()
    for b, t in ((0, 4), (1, 2)):
        np.testing.assert_array_equal(res.Ku[b, t], 0.0)
        np.testing.assert_array_equal(res.kv[b, t], 0.0)
        np.testing.assert_allclose(res.Vxx[b, t], res.Qtt[b, t, :dX, :dX], atol=1e-12)
        np.testing.assert_allclose(res.Vx[b, t], res.Qt[b, t, :dX], atol=1e-12)
        before = game_backward(Fm[b, :t], fv[b, :t], Cm[b, :t], cv[b, :t], dU, mu_u=mu, mu_v=mu,
                               Vxx_final=res.Vxx[b, t], Vx_final=res.Vx[b, t])
        for name in ("Ku", "kv", "Vxx", "u_ok", "v_ok", "solved"):
            np.testing.assert_allclose(getattr(before, name), getattr(res, name)[b, :t + (name == "Vxx")],
                                       atol=1e-10, err_msg=name)


@pytest.mark.parametrize("B", [2, 9])  # rows and lanes
def test_asymmetric_cost_is_solved_by_its_symmetric_part(B):
    """0.5 z'Cm z sees only sym(Cm): both backends give the results of sym(Cm), for the LQR and
    the game (the kernels and the former batched numpy backend used to differ: the kernels read
    the lower triangle, numpy the full matrix)."""
    rng = np.random.default_rng(17)
    dX, dU, dV, T = 4, 2, 2, 6
    for game_dU, dW in ((None, dU), (dU, dU + dV)):
        Fm, fv, Cm, cv = random_problem(rng, (B,), T, dX, dW, game_dU=game_dU, gamma=30.0)
        A = rng.normal(size=Cm.shape)
        Ca = Cm + (A - np.swapaxes(A, -1, -2))  # same quadratic form, asymmetric matrix
        if game_dU is None:
            fields, solve = LQR_FIELDS, lambda C, **kw: lqr_backward(Fm, fv, C, cv, **kw)
        else:
            fields, solve = GAME_FIELDS, lambda C, **kw: game_backward(Fm, fv, C, cv, dU, **kw)
        sym = solve(Cm, backend="reference")
        for backend in ("compiled", "reference"):
            assert_same(solve(Ca, backend=backend), sym, fields)  # Qtt, dJ, Vc included


@pytest.mark.parametrize("game", [False, True])
def test_read_only_and_writable_inputs_share_one_compilation(game):
    """numba compiles per argument type, and a read-only array (np.broadcast_to, a frozen
    result) is another type than a writable one: the kernels get read-only views of their
    inputs, so both kinds of caller run the same compiled kernel (one compilation, not two, on
    a fresh install) and get the same numbers."""
    rng = np.random.default_rng(7)
    dX, dU = 5, 3
    Fm, fv, Cm, cv = random_problem(rng, (2,), 6, dX, dU + (2 if game else 0), game_dU=dU if game else None)
    frozen = []
    for a in (Fm, fv, Cm, cv):
        b = a.copy()
        b.flags.writeable = False
        frozen.append(b)

    B = Fm.shape[0]
    assert not kernels.use_lanes(B, dX)  # the row kernels (the ones the peg runs use)
    terminal = (np.zeros((B, dX, dX)), np.zeros((B, dX)))

    def solve(*args):
        if game:
            return kernels.game_pass(*args, dU, 0.0, 0.0, *terminal)
        return kernels.lqr_pass(*args, 0.0, *terminal)

    a, b = solve(Fm, fv, Cm, cv), solve(*frozen)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    kernel = kernels.rows.game_kernel if game else kernels.rows.lqr_kernel
    assert len(kernel.signatures) == 1, kernel.signatures
    assert all(t.mutable is False for t in kernel.signatures[0][:4])


def test_install_step_caches_the_kernels_every_pass_uses():
    """`python -m gps_idg.maths.kernels` (the README's install step) leaves all five kernels in
    numba's disk cache with the signatures the public passes call them with: a fresh process
    that then runs lqr_backward and game_backward in both layouts (peg-sized rows, youBot-sized
    lanes) and an S-step loads every kernel from the cache and compiles none."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "gps_idg.maths.kernels", "--jobs", "2"], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count(" ready in ") == 5, done.stdout
    probe = """
import numpy as np
from gps_idg.maths import kernels
from gps_idg.maths.idg import game_backward
from gps_idg.maths.lqr import lqr_backward
rng = np.random.default_rng(0)
for B, dX, dU in ((4, 26, 7), (8, 6, 4)):
    n = dX + 2 * dU
    A = rng.normal(size=(B, 3, n, n))
    Cm = A @ np.swapaxes(A, -1, -2) + n * np.eye(n)
    Cm[..., dX + dU:, dX + dU:] = -100.0 * np.eye(dU)
    Fm = 0.1 * rng.normal(size=(B, 3, dX, n))
    cv = rng.normal(size=(B, 3, n))
    lqr_backward(Fm[..., :dX + dU], np.zeros((B, 3, dX)), Cm[..., :dX + dU, :dX + dU], cv[..., :dX + dU])
    game_backward(Fm, np.zeros((B, 3, dX)), Cm, cv, dU)
from gps_idg.maths.kernels import mlp
from gps_idg.policies.neural import GaussianMLPPolicy
from gps_idg.policies.neural_config import SStepConfig
X = rng.normal(size=(40, 26))
GaussianMLPPolicy(26, 7).fit(X, X[:, :7], np.broadcast_to(np.eye(7), (40, 7, 7)),
                             config=SStepConfig(iterations=30, loss_every=10, weight_decay=0))
stats = [k.stats for k in (kernels.rows.lqr_kernel, kernels.rows.game_kernel,
                           kernels.lanes.lqr_kernel, kernels.lanes.game_kernel, mlp.adam_regression)]
print(all(sum(s.cache_hits.values()) == 1 for s in stats), sum(sum(s.cache_misses.values()) for s in stats))
"""
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "0"], out.stdout
