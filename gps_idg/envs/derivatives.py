"""Finite-difference Jacobians of one control step of a MuJoCo model (zero-order hold).

Notation (shapes in brackets):

| symbol | meaning |
|---|---|
| p [dP] | physics state [qpos, qvel]; the models here have hinge and slide joints only, so nq = nv and p lives in its own tangent space (dP = 2 nv) |
| c [nu] | the actuator controls, held for the whole control step |
| n | physics substeps per control step |
| F(p, c) | one control step: n physics steps with c held (plus any state-dependent substep controls) |
| A [dP, dP], B [dP, nu] | dF/dp and dF/dc at (p, c) |

Two routes give the same Jacobians (to finite-difference accuracy):

- `chained_transition_fd`: MuJoCo's `mjd_transitionFD` at every substep k, chained over the
  control step, A = A_n ... A_1 and B = sum_k A_n ... A_{k+1} B_k. A control that a
  `SubstepFeedback` sets from the state before every substep (the youbot's wheel friction) enters
  through its analytic Jacobian G_k: A_k <- A_k + B_k[:, idx] G_k.
- `control_step_fd`: finite differences of the whole control step F. MuJoCo 4 rejects RK4 in
  `mjd_transitionFD`, so RK4 models (the peg arm) take this route.

`step_jacobians` picks the route from the model's integrator. Both restore nothing: they leave the
scratch `data` at the nominal next state.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import mujoco
import numpy as np


class SubstepFeedback(Protocol):
    """Controls that are a function of the physics state, set before every physics substep.

    `indices` [nf] are the actuator indices written by `apply`; `jacobian` returns
    d ctrl[indices] / d p [nf, dP] at the state in `data`. A feedback may also define
    `substeps(model, data) -> int`: the physics step from the state in `data` is then
    integrated as that many steps of timestep / n, the controls held (`advance`; the peg arm's
    RK4 steps of fast motion). `chained_transition_fd` does not support n > 1.
    """

    indices: np.ndarray

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Writes data.ctrl[indices] from data.qpos and data.qvel."""

    def jacobian(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Returns d ctrl[indices] / d [qpos, qvel], shape [nf, nq + nv]."""


@dataclasses.dataclass(frozen=True)
class StepJacobians:
    """Jacobians of one control step p' = F(p, c).

    Attributes:
        A: [dP, dP] dp'/dp.
        B: [dP, nu] dp'/dc (all actuators, in model order).
        p_next: [dP] the nominal next physics state F(p, c).
    """

    A: np.ndarray
    B: np.ndarray
    p_next: np.ndarray


def advance(model: mujoco.MjModel, data: mujoco.MjData, nstep: int,
            feedback: SubstepFeedback | None = None) -> None:
    """Steps `data` by `nstep` physics steps with its ctrl held, applying `feedback` per substep
    (and integrating a substep as `feedback.substeps` shorter steps where it asks for more)."""
    if feedback is None:
        mujoco.mj_step(model, data, nstep)
        return
    substeps = getattr(feedback, 'substeps', None)
    for _ in range(nstep):
        feedback.apply(model, data)
        n = 1 if substeps is None else int(substeps(model, data))
        if n <= 1:
            mujoco.mj_step(model, data)
            continue
        timestep = model.opt.timestep
        model.opt.timestep = timestep / n
        try:
            mujoco.mj_step(model, data, n)
        finally:
            model.opt.timestep = timestep


def _check_model(model: mujoco.MjModel) -> None:
    if model.nq != model.nv:
        raise ValueError(f'derivatives need nq == nv (hinge/slide joints), got nq={model.nq}, '
                         f'nv={model.nv}')
    if model.na:
        raise ValueError(f'derivatives do not handle actuator activations (na={model.na})')


def _load(data: mujoco.MjData, p: np.ndarray, ctrl: np.ndarray, nq: int) -> None:
    data.time = 0.0
    data.qpos[:] = p[:nq]
    data.qvel[:] = p[nq:]
    data.ctrl[:] = ctrl


def _read(data: mujoco.MjData, out: np.ndarray, nq: int) -> np.ndarray:
    out[:nq] = data.qpos
    out[nq:] = data.qvel
    return out


def control_step_fd(model: mujoco.MjModel, data: mujoco.MjData, p: np.ndarray,
                    ctrl: np.ndarray, nstep: int, *, eps: float = 1e-6, centered: bool = False,
                    feedback: SubstepFeedback | None = None) -> StepJacobians:
    """Finite differences of the whole control step F(p, c) (any integrator).

    Args:
        model, data: the MuJoCo model and a scratch MjData (overwritten).
        p: [dP] physics state [qpos, qvel].
        ctrl: [nu] controls held over the step.
        nstep: physics substeps per control step.
        eps: perturbation size (state and control units).
        centered: central (2 (dP + nu) steps) instead of forward (dP + nu + 1) differences.
        feedback: state-dependent substep controls (their ctrl entries get zero columns in B).

    Returns:
        StepJacobians(A [dP, dP], B [dP, nu], p_next [dP]); `data` is left at p_next.
    """
    _check_model(model)
    nq, nu = model.nq, model.nu
    dP = nq + model.nv
    p = np.asarray(p, dtype=np.float64)
    ctrl = np.asarray(ctrl, dtype=np.float64)
    z = np.concatenate([p, ctrl])
    n_in = dP + nu
    plus = np.empty((n_in, dP))
    minus = np.empty((n_in, dP)) if centered else None

    def run(zz: np.ndarray, out: np.ndarray) -> np.ndarray:
        _load(data, zz[:dP], zz[dP:], nq)
        advance(model, data, nstep, feedback)
        return _read(data, out, nq)

    for i in range(n_in):
        zi = z.copy()
        zi[i] += eps
        run(zi, plus[i])
        if centered:
            zi[i] = z[i] - eps
            run(zi, minus[i])
    nominal = run(z, np.empty(dP))  # last, so that `data` is left at the nominal next state
    if centered:
        jac = (plus - minus).T / (2.0 * eps)
    else:
        jac = (plus - nominal).T / eps
    return StepJacobians(A=jac[:, :dP].copy(), B=jac[:, dP:].copy(), p_next=nominal)


def chained_transition_fd(model: mujoco.MjModel, data: mujoco.MjData, p: np.ndarray,
                          ctrl: np.ndarray, nstep: int, *, eps: float = 1e-6,
                          centered: bool = False,
                          feedback: SubstepFeedback | None = None) -> StepJacobians:
    """`mujoco.mjd_transitionFD` at every substep, chained over the control step.

    Same arguments and result as `control_step_fd`. The integrator must be one that
    mjd_transitionFD supports (Euler, implicit, implicitfast).
    """
    _check_model(model)
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        raise ValueError('mjd_transitionFD does not support RK4; use control_step_fd')
    nq, nu = model.nq, model.nu
    dP = nq + model.nv
    _load(data, np.asarray(p, dtype=np.float64), np.asarray(ctrl, dtype=np.float64), nq)
    a_sub = np.zeros((dP, dP))
    b_sub = np.zeros((dP, nu))
    a_tot = np.eye(dP)
    b_tot = np.zeros((dP, nu))
    substeps = getattr(feedback, 'substeps', None)
    for _ in range(nstep):
        if feedback is not None:
            feedback.apply(model, data)
        if substeps is not None and substeps(model, data) > 1:
            raise ValueError('chained_transition_fd does not support subdivided substeps; use control_step_fd')
        mujoco.mjd_transitionFD(model, data, eps, centered, a_sub, b_sub, None, None)
        if feedback is not None:
            a_eff = a_sub + b_sub[:, feedback.indices] @ feedback.jacobian(model, data)
        else:
            a_eff = a_sub
        a_tot = a_eff @ a_tot
        b_tot = a_eff @ b_tot + b_sub
        mujoco.mj_step(model, data)
    return StepJacobians(A=a_tot, B=b_tot, p_next=_read(data, np.empty(dP), nq))


def step_jacobians(model: mujoco.MjModel, data: mujoco.MjData, p: np.ndarray,
                   ctrl: np.ndarray, nstep: int, *, eps: float = 1e-6, centered: bool = False,
                   feedback: SubstepFeedback | None = None) -> StepJacobians:
    """Jacobians of one control step: chained mjd_transitionFD, or whole-step FD for RK4."""
    route = (control_step_fd if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
             else chained_transition_fd)
    return route(model, data, p, ctrl, nstep, eps=eps, centered=centered, feedback=feedback)
