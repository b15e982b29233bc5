"""GpsEnvironment: a dm-control Environment with the interface that GPS and iDG need.

Layering follows dm-control: each task module has a pure `make_model(...)` (MJCF text), a
`GpsPhysics` subclass with named measurements, and a `GpsTask` subclass with the episode logic
and the GPS state. `GpsEnvironment` adds the flat GPS state, the disturbance channel, a fast
one-step map from an arbitrary state, Jacobians and task metrics.

Notation: dX GPS state size, dP = nq + nv physics state [qpos, qvel] (the first dP entries of the
GPS state), dU action size, dV disturbance size, T steps per episode.

Actuators: the first dU actuators take the action u, the next dV take the disturbance v (same
transmission, unbounded), any further ones are set by the physics itself every substep
(`GpsPhysics.substep_feedback`, e.g. wheel friction).
"""

from __future__ import annotations

import abc
import collections
import dataclasses
import math

import dm_env
import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_env import specs

from gps_idg.envs import derivatives


class GpsPhysics(dm_mujoco.Physics):
    """dm-control Physics whose control step may set state-dependent controls per substep."""

    @property
    def substep_feedback(self) -> derivatives.SubstepFeedback | None:
        """Controls the physics sets from the state before every substep (None: none)."""
        return None

    def advance(self, data: mujoco.MjData, nstep: int) -> None:
        """Steps any MjData of this model by `nstep` physics steps with its ctrl held."""
        derivatives.advance(self.model.ptr, data, nstep, self.substep_feedback)

    def step(self, nstep: int = 1) -> None:
        """Advances the physics by `nstep` substeps and brings derived quantities up to date."""
        with self.check_invalid_state():
            self.advance(self.data.ptr, nstep)
            mujoco.mj_forward(self.model.ptr, self.data.ptr)


class GpsTask(control.Task, abc.ABC):
    """Episode logic and GPS state of one task condition.

    Subclasses set `dU`, `dV`, `state_dim`, `default_camera` and implement `gps_state`,
    `state_jacobian`, `metrics`, `get_observation` and `get_reward`.

    Args:
        p0: [dP] initial physics state [qpos, qvel].
        init_noise: std of Gaussian noise added to the initial qpos at reset (qpos units).
        seed: seed of the task's numpy Generator (used for the reset noise only).
    """

    dU: int
    dV: int
    state_dim: int
    default_camera: str | int = -1
    video_camera: str | int | None = None
    """Camera of rollout videos (`gps_idg.media`); None: `default_camera`."""

    def __init__(self, p0: np.ndarray, *, init_noise: float = 0.0, seed: int | None = None):
        self._p0 = np.array(p0, dtype=np.float64)
        self._init_noise = float(init_noise)
        self._rng = np.random.default_rng(seed)

    @property
    def p0(self) -> np.ndarray:
        """[dP] nominal initial physics state (a copy)."""
        return self._p0.copy()

    def initialize_episode(self, physics: GpsPhysics) -> None:
        nq = physics.model.nq
        qpos = self._p0[:nq].copy()
        if self._init_noise > 0.0:
            qpos += self._init_noise * self._rng.standard_normal(nq)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = self._p0[nq:]
        physics.data.ctrl[:] = 0.0

    def before_step(self, action, physics: GpsPhysics) -> None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.dU,):
            raise ValueError(f'action must have shape ({self.dU},), got {action.shape}')
        physics.data.ctrl[:self.dU] = action

    def action_spec(self, physics: GpsPhysics) -> specs.BoundedArray:
        ctrlrange = physics.model.actuator_ctrlrange[:self.dU]
        return specs.BoundedArray((self.dU,), np.float64, minimum=ctrlrange[:, 0],
                                  maximum=ctrlrange[:, 1], name='action')

    @abc.abstractmethod
    def gps_state(self, physics: GpsPhysics, data: mujoco.MjData) -> np.ndarray:
        """[dX] GPS state of the physics state held in `data` (may update its kinematics)."""

    @abc.abstractmethod
    def state_jacobian(self, physics: GpsPhysics, data: mujoco.MjData) -> np.ndarray:
        """[dX, dP] Jacobian of the GPS state w.r.t. the physics state held in `data`."""

    @abc.abstractmethod
    def metrics(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """Task metrics of trajectories xs [..., T+1, dX]; see GpsEnvironment.metrics."""


@dataclasses.dataclass(frozen=True)
class Linearization:
    """Jacobians of the control-step map along a trajectory (leading batch axes [...], then T).

    Physics part (p = x[:dP], p' = f(p, u, v)):
        dfdx [..., T, dP, dP], dfdu [..., T, dP, dU], dfdv [..., T, dP, dV].
    Full GPS state (x' = g(f(x[:dP], u, v)), derived entries recomputed from p'):
        dfdx_full [..., T, dX, dX] (zero columns for the derived entries of x),
        dfdu_full [..., T, dX, dU], dfdv_full [..., T, dX, dV], and the affine term
        fc_full [..., T, dX] = x_next - dfdx_full x - dfdu_full u - dfdv_full v, so that
        x' ~= dfdx_full x + dfdu_full u + dfdv_full v + fc_full.
    Derived entries:
        dx_dp [..., T, dX, dP] Jacobian of the GPS state w.r.t. the physics state at x_t,
        x_next [..., T, dX] the simulated next state from (x_t, u_t, v_t).
    """

    dfdx: np.ndarray
    dfdu: np.ndarray
    dfdv: np.ndarray
    dx_dp: np.ndarray
    x_next: np.ndarray
    dfdx_full: np.ndarray
    dfdu_full: np.ndarray
    dfdv_full: np.ndarray
    fc_full: np.ndarray


class GpsEnvironment(control.Environment):
    """dm_env Environment of one task condition, plus the GPS interface.

    Args:
        physics: the task's GpsPhysics.
        task: the task's GpsTask.
        n_sub_steps: physics steps per control step (zero-order hold).
        T: control steps per episode.
        condition: this environment's condition index.
        num_conditions: number of training conditions (indices 0 .. num_conditions - 1).
        held_out_conditions: further condition indices, not used for training.
        fd_eps: finite-difference perturbation of `linearize` (state and control units).
        fd_centered: central instead of forward differences in `linearize` (twice the cost).
    """

    PhysicsError = control.PhysicsError
    """What `step`, `step_state` and `linearize` raise where the simulation diverged (dm-control's
    class, here for code that takes an environment without importing dm-control or the envs:
    `gps_idg.maths.ilqg.Model.from_env`)."""

    def __init__(self, physics: GpsPhysics, task: GpsTask, *, n_sub_steps: int, T: int,
                 condition: int, num_conditions: int, held_out_conditions: tuple[int, ...],
                 fd_eps: float = 1e-6, fd_centered: bool = False):
        super().__init__(physics, task, n_sub_steps=n_sub_steps, legacy_step=False)
        self._step_limit = int(T)  # exact step count (dm-control divides floats)
        model = physics.model.ptr
        if model.nq != model.nv or model.na:
            raise ValueError('GpsEnvironment needs hinge/slide joints only and no activations')
        if model.nu < task.dU + task.dV:
            raise ValueError(f'model has {model.nu} actuators, task needs dU + dV = '
                             f'{task.dU + task.dV}')
        self._n_sub = int(n_sub_steps)
        self._T = int(T)
        self._condition = int(condition)
        self._num_conditions = int(num_conditions)
        self._held_out = tuple(int(c) for c in held_out_conditions)
        self._fd_eps = float(fd_eps)
        self._fd_centered = bool(fd_centered)
        self._scratch = mujoco.MjData(model)
        self._scratch_warnings = self._scratch.warning.number  # a view of MuJoCo's counters
        self._ctrl = np.zeros(model.nu)
        physics.data.ctrl[:] = 0.0
        mujoco.mj_forward(model, physics.data.ptr)

    # ---------------------------------------------------------------- sizes and conditions
    @property
    def dX(self) -> int:
        """GPS state size."""
        return self._task.state_dim

    @property
    def dU(self) -> int:
        """Action size."""
        return self._task.dU

    @property
    def dV(self) -> int:
        """Disturbance size."""
        return self._task.dV

    @property
    def T(self) -> int:
        """Control steps per episode."""
        return self._T

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) [dU] of the torques the actuators apply: MuJoCo clamps a command to its
        ctrlrange where the actuator is ctrllimited (+-inf elsewhere)."""
        model = self._physics.model
        limited = np.asarray(model.actuator_ctrllimited[:self.dU], dtype=bool)
        rng = np.asarray(model.actuator_ctrlrange[:self.dU], dtype=np.float64)
        low = np.where(limited, rng[:, 0], -np.inf)
        high = np.where(limited, rng[:, 1], np.inf)
        return low, high

    @property
    def dt(self) -> float:
        """Control step (seconds)."""
        return self._physics.timestep() * self._n_sub

    @property
    def n_sub_steps(self) -> int:
        """Physics steps per control step."""
        return self._n_sub

    @property
    def physics_dim(self) -> int:
        """dP = nq + nv, the leading [qpos, qvel] part of the GPS state."""
        return self._physics.model.nq + self._physics.model.nv

    @property
    def condition(self) -> int:
        """This environment's condition index."""
        return self._condition

    @property
    def num_conditions(self) -> int:
        """Number of training conditions (0 .. num_conditions - 1)."""
        return self._num_conditions

    @property
    def held_out_conditions(self) -> tuple[int, ...]:
        """Condition indices kept out of training (for generalisation tests)."""
        return self._held_out

    @property
    def x0(self) -> np.ndarray:
        """[dX] nominal initial GPS state (without reset noise)."""
        return self._to_state(self._task.p0)

    def disturbance_spec(self) -> specs.Array:
        """Spec of the disturbance v (unbounded, same units as the action)."""
        return specs.Array((self.dV,), np.float64, name='disturbance')

    # ---------------------------------------------------------------- state
    def state(self) -> np.ndarray:
        """[dX] GPS state of the current physics state."""
        return self._task.gps_state(self._physics, self._physics.data.ptr)

    def set_state(self, x: np.ndarray) -> None:
        """Sets the physics state from x [dX] (or [dP]); derived entries are ignored."""
        p = self._physics_part(x)
        nq = self._physics.model.nq
        data = self._physics.data.ptr
        data.qpos[:] = p[:nq]
        data.qvel[:] = p[nq:]
        mujoco.mj_forward(self._physics.model.ptr, data)

    def _physics_part(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape not in ((self.dX,), (self.physics_dim,)):
            raise ValueError(f'state must have shape ({self.dX},), got {x.shape}')
        return x[:self.physics_dim]

    def _load(self, p: np.ndarray) -> mujoco.MjData:
        data = self._scratch
        nq = self._physics.model.nq
        data.time = 0.0
        self._scratch_warnings[:] = 0
        data.qpos[:] = p[:nq]
        data.qvel[:] = p[nq:]
        return data

    def _to_state(self, p: np.ndarray) -> np.ndarray:
        return self._task.gps_state(self._physics, self._load(p))

    # ---------------------------------------------------------------- stepping
    def step(self, action, disturbance=None) -> dm_env.TimeStep:
        """One control step; v (`disturbance`, [dV]) is added to the action for this step only.

        A disturbance of None or zeros is the nominal system.
        """
        dU, dV = self.dU, self.dV
        ctrl = self._physics.data.ctrl
        ctrl[dU:dU + dV] = self._disturbance(disturbance)
        try:
            return super().step(action)
        finally:
            ctrl[dU:dU + dV] = 0.0

    def _disturbance(self, v) -> np.ndarray | float:
        if v is None:
            return 0.0
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (self.dV,):
            raise ValueError(f'disturbance must have shape ({self.dV},), got {v.shape}')
        return v

    def _control(self, u, v) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.dU,):
            raise ValueError(f'action must have shape ({self.dU},), got {u.shape}')
        ctrl = self._ctrl
        ctrl[:] = 0.0
        ctrl[:self.dU] = u
        ctrl[self.dU:self.dU + self.dV] = self._disturbance(v)
        return ctrl

    def step_state(self, x: np.ndarray, u: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
        """One control step from an arbitrary state, without touching the episode.

        Args:
            x: [..., dX] (or [..., dP]) states; derived entries are ignored.
            u: [..., dU] actions.
            v: [..., dV] disturbances, or None (nominal).

        Returns:
            [..., dX] next states.

        Raises:
            dm_control.rl.control.PhysicsError: as `step`, where the simulation diverged
            (MuJoCo raised a warning, e.g. mjWARN_BADQACC, and reset its data) or left a
            non-finite state; also for a non-finite x or u.
        """
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        batch = x.shape[:-1]
        if not batch:
            return self._step_one(x, u, v)
        u = np.broadcast_to(u, batch + (self.dU,))
        if v is not None:
            v = np.broadcast_to(np.asarray(v, dtype=np.float64), batch + (self.dV,))
        out = np.empty(batch + (self.dX,))
        for idx in np.ndindex(*batch):
            out[idx] = self._step_one(x[idx], u[idx], None if v is None else v[idx])
        return out

    def _step_one(self, x, u, v) -> np.ndarray:
        data = self._load(self._physics_part(x))
        data.ctrl[:] = self._control(u, v)
        self._physics.advance(data, self._n_sub)
        self._check_scratch()
        return self._task.gps_state(self._physics, data)

    def _check_scratch(self) -> None:
        """Raise `PhysicsError`, as `step` does, if MuJoCo raised a warning while stepping the
        scratch data (a diverged simulation, which MuJoCo resets to the model's rest state) or
        left a non-finite state."""
        data = self._scratch
        if self._scratch_warnings.any():
            names = [name for name, n in zip(mujoco.mjtWarning.__members__, self._scratch_warnings) if n]
            raise control.PhysicsError(f'Physics state is invalid. Warning(s) raised: {", ".join(names)}')
        # (MuJoCo checks the state before each step, not after the last: inf or NaN norms)
        if not math.isfinite(mujoco.mju_norm(data.qpos) + mujoco.mju_norm(data.qvel)):
            raise control.PhysicsError('Physics state is invalid: non-finite qpos or qvel')

    # ---------------------------------------------------------------- derivatives
    def linearize(self, xs: np.ndarray, us: np.ndarray,
                  vs: np.ndarray | None = None) -> Linearization:
        """Jacobians of the control-step map at every (x_t, u_t, v_t).

        Args:
            xs: [..., T, dX] states (derived entries are ignored), us: [..., T, dU],
            vs: [..., T, dV] or None (zero disturbance). T may be any length.

        Returns:
            Linearization with dfdx, dfdu, dfdv (physics state), dx_dp, x_next and the full-state
            dfdx_full, dfdu_full, dfdv_full, fc_full.
        """
        xs = np.asarray(xs, dtype=np.float64)
        us = np.asarray(us, dtype=np.float64)
        if xs.shape[-1] not in (self.dX, self.physics_dim) or us.shape[-1] != self.dU:
            raise ValueError(f'xs [..., T, {self.dX}] and us [..., T, {self.dU}] expected, got '
                             f'{xs.shape} and {us.shape}')
        if xs.shape[:-1] != us.shape[:-1]:
            raise ValueError(f'xs and us lead with different axes: {xs.shape}, {us.shape}')
        lead = xs.shape[:-1]
        if vs is None:
            vs = np.zeros(lead + (self.dV,))
        vs = np.asarray(vs, dtype=np.float64)
        if vs.shape != lead + (self.dV,):
            raise ValueError(f'vs must have shape {lead + (self.dV,)}, got {vs.shape}')
        dX, dP, dU, dV = self.dX, self.physics_dim, self.dU, self.dV
        model = self._physics.model.ptr
        feedback = self._physics.substep_feedback
        dfdx = np.empty(lead + (dP, dP))
        dfdu = np.empty(lead + (dP, dU))
        dfdv = np.empty(lead + (dP, dV))
        dx_dp = np.empty(lead + (dX, dP))
        dxn_dp = np.empty(lead + (dX, dP))
        x_next = np.empty(lead + (dX,))
        for idx in np.ndindex(*lead):
            p = xs[idx][:dP]
            self._scratch_warnings[:] = 0
            jac = derivatives.step_jacobians(
                model, self._scratch, p, self._control(us[idx], vs[idx]), self._n_sub,
                eps=self._fd_eps, centered=self._fd_centered, feedback=feedback)
            self._check_scratch()
            dfdx[idx] = jac.A
            dfdu[idx] = jac.B[:, :dU]
            dfdv[idx] = jac.B[:, dU:dU + dV]
            data = self._load(jac.p_next)
            x_next[idx] = self._task.gps_state(self._physics, data)
            dxn_dp[idx] = self._task.state_jacobian(self._physics, data)
            dx_dp[idx] = self._task.state_jacobian(self._physics, self._load(p))
        dfdx_full = np.zeros(lead + (dX, dX))
        dfdx_full[..., :dP] = dxn_dp @ dfdx
        dfdu_full = dxn_dp @ dfdu
        dfdv_full = dxn_dp @ dfdv
        x_full = np.zeros(lead + (dX,))
        x_full[..., :dP] = xs[..., :dP]
        fc_full = (x_next - np.einsum('...ij,...j->...i', dfdx_full, x_full)
                   - np.einsum('...ij,...j->...i', dfdu_full, us)
                   - np.einsum('...ij,...j->...i', dfdv_full, vs))
        return Linearization(dfdx=dfdx, dfdu=dfdu, dfdv=dfdv, dx_dp=dx_dp, x_next=x_next,
                             dfdx_full=dfdx_full, dfdu_full=dfdu_full, dfdv_full=dfdv_full,
                             fc_full=fc_full)

    # ---------------------------------------------------------------- metrics and rendering
    def metrics(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """Task metrics of trajectories xs [..., T+1, dX].

        Returns a dict with at least `distance` [...] (metres, at the final step),
        `min_distance` [...] (metres, closest approach) and `success` [...] (bool).
        """
        xs = np.asarray(xs, dtype=np.float64)
        if xs.ndim < 2 or xs.shape[-1] != self.dX:
            raise ValueError(f'xs must have shape [..., T+1, {self.dX}], got {xs.shape}')
        return self._task.metrics(xs)

    def render(self, height: int = 240, width: int = 320,
               camera_id: int | str | None = None) -> np.ndarray:
        """uint8 [height, width, 3] camera frame of the current state (MUJOCO_GL=egl headless)."""
        camera = self._task.default_camera if camera_id is None else camera_id
        return self._physics.render(height=height, width=width, camera_id=camera)

    @property
    def video_camera(self) -> str | int:
        """The camera rollout videos use: one that frames the robot and the goal."""
        cam = self._task.video_camera
        return self._task.default_camera if cam is None else cam


def observation_from_state(x: np.ndarray, parts: tuple[tuple[str, int], ...]
                           ) -> collections.OrderedDict:
    """Splits a flat state into named observation entries of the given sizes (in order)."""
    obs = collections.OrderedDict()
    start = 0
    for name, size in parts:
        obs[name] = x[start:start + size].copy()
        start += size
    return obs
