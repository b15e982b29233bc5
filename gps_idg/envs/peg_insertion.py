"""Peg insertion: a PR2-like 7-DoF arm puts a peg into a square hole (the GPS benchmark task).

GPS state (dX = 26), in this order:

| entries | meaning | units |
|---|---|---|
| 0:7 | joint angles (shoulder_pan, shoulder_lift, upper_arm_roll, elbow_flex, forearm_roll, wrist_flex, wrist_roll) | rad |
| 7:14 | joint velocities | rad/s |
| 14:17, 17:20 | end-effector points: peg bottom xyz, peg top xyz (world frame) | m |
| 20:26 | their velocities J(q) qdot (site Jacobians) | m/s |

Action: 7 joint torques (N m, bounded +-100); disturbance: 7 joint torques added to them.
Control step 0.05 s = 5 RK4 steps of 0.01 s, T = 100 (5 s episodes).

Conditions shift the arm's base in the horizontal plane (the hole stays put):
training 0..3 = (-0.08, -0.08), (-0.08, 0.08), (0.08, 0.08), (0.08, -0.08) m; held out 4..7 =
(0, 0), (0.04, 0.04), (-0.04, 0.04), (0, -0.06) m.
"""

from __future__ import annotations

import importlib.resources
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from gps_idg.envs import base

_CONTROL_TIMESTEP = 0.05  # (seconds) 5 physics steps of 0.01 s
_DEFAULT_T = 100  # control steps per episode (5 s)
_BASE_POS = np.array([0.0, -0.188, 0.0])  # (m) nominal arm root in the world frame
X0_JOINTS = np.array([0.1, 0.1, -1.54, -1.7, 1.54, -0.2, 0.0])  # (rad) initial joint angles
BASE_OFFSETS = np.array([  # (m) base shift (x, y) of each condition
    [-0.08, -0.08], [-0.08, 0.08], [0.08, 0.08], [0.08, -0.08],  # training 0..3
    [0.0, 0.0], [0.04, 0.04], [-0.04, 0.04], [0.0, -0.06],  # held out 4..7
])
NUM_TRAINING_CONDITIONS = 4
EE_TARGET = np.array([0.0, 0.3, -0.5, 0.0, 0.3, -0.2])  # (m) peg bottom, peg top at the goal
HOLE_CENTRE = np.array([0.0, 0.3])  # (m) hole axis (x, y)
HOLE_SIZE = 0.066  # (m) side of the square hole
TABLE_TOP_Z = -0.40  # (m)
HOLE_FLOOR_Z = -0.50  # (m)
PEG_LENGTH = 0.30  # (m)
PEG_RADIUS = 0.028  # (m)
SUCCESS_THRESHOLD = 0.06  # (m) final-step peg-bottom distance for `success`
CLOSEST_THRESHOLD = 0.10  # (m) closest-approach distance (the hole depth), GPS's criterion
JOINTS = ('shoulder_pan', 'shoulder_lift', 'upper_arm_roll', 'elbow_flex', 'forearm_roll',
          'wrist_flex', 'wrist_roll')
EE_SITES = ('peg_bottom', 'peg_top')
JOINT_ANGLES = slice(0, 7)
JOINT_VELOCITIES = slice(7, 14)
EE_POINTS = slice(14, 20)
EE_VELOCITIES = slice(20, 26)
_STATE_DIM = 26
MAX_TURN_PER_STEP = 1.5  # (rad) the most any joint turns in one RK4 step (at the step's start)


class FastMotionSubsteps:
    """Substep feedback that sets no control: it subdivides the RK4 step of fast motion.

    A physics step of 0.01 s is integrated as n = ceil(max_j |qdot_j| dt / MAX_TURN_PER_STEP)
    RK4 steps of dt / n (the control held), so that no joint turns more than 1.5 rad in one RK4
    step; n = 1, MuJoCo's own step unchanged to the last bit, while every joint is below
    150 rad/s. A torque held at the end of the range spins the unlimited roll joints up towards
    tau / damping = 1000 rad/s, and a single 0.01 s RK4 step of a spin of several radians
    diverges (docs/envs.md). The model (its torques, damping, limits) is unchanged.
    """

    indices = np.zeros(0, dtype=int)

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.max_turn = MAX_TURN_PER_STEP
        self._speed = self.max_turn / model.opt.timestep  # (rad/s) below it: one step

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Sets no control."""

    def jacobian(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.zeros((0, model.nq + model.nv))

    def substeps(self, model: mujoco.MjModel, data: mujoco.MjData) -> int:
        """RK4 steps for the next physics step of `data`: 1 below 150 rad/s on every joint."""
        qvel = data.qvel
        if mujoco.mju_norm(qvel) <= self._speed:  # (the 2-norm bounds every |qdot_j|; cheap)
            return 1
        turn = float(np.max(np.abs(qvel))) * model.opt.timestep
        return max(1, int(np.ceil(turn / self.max_turn))) if np.isfinite(turn) else 1


def make_model(base_offset=(0.0, 0.0)) -> str:
    """MJCF text of the arm, peg and table, with the arm base shifted by (dx, dy) metres."""
    text = importlib.resources.files('gps_idg.envs').joinpath('assets/peg_insertion.xml')
    root = ET.fromstring(text.read_text())
    body = root.find(".//body[@name='arm_base']")
    pos = _BASE_POS + np.array([base_offset[0], base_offset[1], 0.0])
    body.set('pos', ' '.join(f'{c:.6g}' for c in pos))
    return ET.tostring(root, encoding='unicode')


class Physics(base.GpsPhysics):
    """Arm physics with end-effector measurements on any MjData of the model; fast motion is
    integrated in shorter RK4 steps (`FastMotionSubsteps`)."""

    @property
    def substep_feedback(self) -> FastMotionSubsteps:
        substeps = getattr(self, '_substeps', None)
        if substeps is None or substeps.model is not self.model.ptr:
            substeps = FastMotionSubsteps(self.model.ptr)
            self._substeps = substeps
        return substeps

    def site_ids(self) -> np.ndarray:
        """[2] MuJoCo ids of the peg bottom and top sites."""
        ids = getattr(self, '_ee_site_ids', None)
        if ids is None:
            ids = np.array([mujoco.mj_name2id(self.model.ptr, mujoco.mjtObj.mjOBJ_SITE, s)
                            for s in EE_SITES])
            self._ee_site_ids = ids
        return ids

    def ee_kinematics(self, data: mujoco.MjData | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Peg end points [2, 3] (m) and their position Jacobians [2, 3, nv] at data's qpos."""
        model = self.model.ptr
        data = self.data.ptr if data is None else data
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        ids = self.site_ids()
        jac = np.zeros((2, 3, model.nv))
        for i, site in enumerate(ids):
            mujoco.mj_jacSite(model, data, jac[i], None, site)
        return data.site_xpos[ids].copy(), jac

    def ee_points(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """[6] peg bottom xyz, peg top xyz (m, world frame)."""
        return self.ee_kinematics(data)[0].ravel()

    def ee_distance(self) -> float:
        """Distance (m) of the peg bottom from its target at the hole floor."""
        return float(np.linalg.norm(self.ee_points()[:3] - EE_TARGET[:3]))


class PegInsertion(base.GpsTask):
    """Episode logic: start at X0_JOINTS at rest, reward = -peg-bottom distance (m)."""

    dU = 7
    dV = 7
    state_dim = _STATE_DIM
    default_camera = 'side'
    observation_parts = (('joint_angles', 7), ('joint_velocities', 7), ('ee_points', 6),
                         ('ee_velocities', 6))

    def __init__(self, *, success_threshold: float = SUCCESS_THRESHOLD,
                 init_noise: float = 0.0, seed: int | None = None,
                 jacobian_eps: float = 1e-6):
        super().__init__(np.concatenate([X0_JOINTS, np.zeros(7)]), init_noise=init_noise,
                         seed=seed)
        self.success_threshold = float(success_threshold)
        self._jacobian_eps = float(jacobian_eps)

    def gps_state(self, physics: Physics, data: mujoco.MjData) -> np.ndarray:
        pos, jac = physics.ee_kinematics(data)
        vel = jac @ data.qvel
        return np.concatenate([data.qpos, data.qvel, pos.ravel(), vel.ravel()])

    def state_jacobian(self, physics: Physics, data: mujoco.MjData) -> np.ndarray:
        """[26, 14]: identity on [q, qdot], J on the points, [d(J qdot)/dq, J] on their velocities.

        d(J qdot)/dq is a central difference of the site Jacobians in q.
        """
        nv = physics.model.nv
        qpos = data.qpos.copy()
        qvel = data.qvel.copy()
        eps = self._jacobian_eps
        dvel_dq = np.empty((6, nv))
        for i in range(nv):
            data.qpos[i] = qpos[i] + eps
            jac_plus = physics.ee_kinematics(data)[1]
            data.qpos[i] = qpos[i] - eps
            jac_minus = physics.ee_kinematics(data)[1]
            data.qpos[i] = qpos[i]
            dvel_dq[:, i] = ((jac_plus - jac_minus) @ qvel).ravel() / (2.0 * eps)
        jac = physics.ee_kinematics(data)[1].reshape(6, nv)
        out = np.zeros((_STATE_DIM, 2 * nv))
        out[:2 * nv, :2 * nv] = np.eye(2 * nv)
        out[EE_POINTS, :nv] = jac
        out[EE_VELOCITIES, :nv] = dvel_dq
        out[EE_VELOCITIES, nv:] = jac
        return out

    def get_observation(self, physics: Physics):
        return base.observation_from_state(self.gps_state(physics, physics.data.ptr),
                                           self.observation_parts)

    def get_reward(self, physics: Physics) -> float:
        return -physics.ee_distance()

    def metrics(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """distance / min_distance: peg bottom to its target (m); success: final distance below
        `success_threshold`; success_closest: closest approach within the hole depth (0.10 m)."""
        dist = np.linalg.norm(xs[..., EE_POINTS][..., :3] - EE_TARGET[:3], axis=-1)
        final = dist[..., -1]
        closest = dist.min(axis=-1)
        return {'distance': final, 'min_distance': closest,
                'success': final < self.success_threshold,
                'success_closest': closest < CLOSEST_THRESHOLD}


def table_contact(xs: np.ndarray, margin: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Where a trajectory's peg first comes down to the table: (step [...], int, -1 where it never
    does; lateral offset [...] (m) of the peg bottom from the hole axis at that step, NaN where
    never). "Down" means the peg bottom within `margin` above the table top or below it (in the
    hole), so a peg that drops straight in has an offset below the clearance
    HOLE_SIZE / 2 - PEG_RADIUS (5 mm) and one that lands on the table a larger one.

    Args:
      xs: states [..., T, dX] (x_0 .. x_T).
    """
    bottom = np.asarray(xs)[..., EE_POINTS][..., :3]
    down = bottom[..., 2] <= TABLE_TOP_Z + margin
    step = np.where(down.any(axis=-1), down.argmax(axis=-1), -1)
    at = np.take_along_axis(bottom, np.maximum(step, 0)[..., None, None], axis=-2)[..., 0, :]
    offset = np.linalg.norm(at[..., :2] - HOLE_CENTRE, axis=-1)
    return step, np.where(step >= 0, offset, np.nan)


def final_motion(xs: np.ndarray, steps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """How a trajectory's peg ends: (speed [...]: the mean distance (m) the peg bottom moves per
    control step over the last `steps` steps; lateral offset [...] (m) of the peg bottom from the
    hole axis at the last step).

    A noiseless network rollout that fails with its peg bottom at the table's height, a few
    centimetres off the axis and moving a fraction of a millimetre per step, has met a state
    where its stationary policy's torques all but balance the contact forces (docs/gps.md).

    Args:
      xs: states [..., T+1, dX] (x_0 .. x_T), T >= steps.
    """
    bottom = np.asarray(xs)[..., EE_POINTS][..., :3]
    tail = bottom[..., -steps - 1:, :]
    speed = np.linalg.norm(np.diff(tail, axis=-2), axis=-1).mean(axis=-1)
    offset = np.linalg.norm(bottom[..., -1, :2] - HOLE_CENTRE, axis=-1)
    return speed, offset


class PegInsertionEnvironment(base.GpsEnvironment):
    """GpsEnvironment of the peg task, with the end-effector layout for costs."""

    ee_target = EE_TARGET.copy()  # (m) [6] peg bottom xyz, peg top xyz at the goal
    ee_slice = EE_POINTS  # state entries of the end-effector points
    ee_velocity_slice = EE_VELOCITIES  # state entries of their velocities

    def __init__(self, *args, base_offset, **kwargs):
        super().__init__(*args, **kwargs)
        self.base_offset = np.array(base_offset, dtype=np.float64)  # (m) (dx, dy) of the base

    def ee_points(self, x: np.ndarray) -> np.ndarray:
        """[..., 6] end-effector points of states x [..., 26] (m)."""
        return np.asarray(x)[..., EE_POINTS]


def make(condition: int = 0, seed: int | None = None, *, base_offset=None,
         success_threshold: float = SUCCESS_THRESHOLD, init_noise: float = 0.0,
         T: int = _DEFAULT_T, fd_eps: float = 1e-6,
         fd_centered: bool = False) -> PegInsertionEnvironment:
    """Peg insertion environment for one condition.

    Args:
        condition: 0..3 training, 4..7 held out (see BASE_OFFSETS).
        seed: seed of the reset noise.
        base_offset: (dx, dy) metres, overrides the condition's base offset.
        success_threshold: final-step peg-bottom distance (m) counted as success.
        init_noise: std (rad) of Gaussian noise on the initial joint angles at reset.
        T: control steps per episode.
        fd_eps, fd_centered: finite differences of `linearize`.
    """
    if not 0 <= condition < len(BASE_OFFSETS):
        raise ValueError(f'peg_insertion has conditions 0..{len(BASE_OFFSETS) - 1}, '
                         f'got {condition}')
    offset = BASE_OFFSETS[condition] if base_offset is None else np.asarray(base_offset, float)
    if offset.shape != (2,):
        raise ValueError(f'base_offset must be (dx, dy), got {base_offset!r}')
    physics = Physics.from_xml_string(make_model(offset))
    task = PegInsertion(success_threshold=success_threshold, init_noise=init_noise, seed=seed)
    return PegInsertionEnvironment(
        physics, task, n_sub_steps=int(round(_CONTROL_TIMESTEP / physics.timestep())), T=T,
        condition=condition, num_conditions=NUM_TRAINING_CONDITIONS,
        held_out_conditions=tuple(range(NUM_TRAINING_CONDITIONS, len(BASE_OFFSETS))),
        fd_eps=fd_eps, fd_centered=fd_centered, base_offset=offset)


def inverse_kinematics(env: PegInsertionEnvironment, targets: np.ndarray,
                       q_init: np.ndarray | None = None, *, iterations: int = 200,
                       damping: float = 1e-3, tol: float = 1e-6) -> np.ndarray:
    """Joint angles that put the peg's end points at `targets` [6] (damped least squares).

    Joint limits are respected by clipping after every Gauss-Newton step. Works on its own
    MjData; the episode state is untouched. Returns q [7] (rad).
    """
    physics = env.physics
    model = physics.model.ptr
    data = mujoco.MjData(model)
    q = X0_JOINTS.copy() if q_init is None else np.array(q_init, dtype=np.float64)
    lo = np.where(model.jnt_limited, model.jnt_range[:, 0], -np.inf)
    hi = np.where(model.jnt_limited, model.jnt_range[:, 1], np.inf)
    for _ in range(iterations):
        data.qpos[:] = q
        pos, jac = physics.ee_kinematics(data)
        err = np.asarray(targets, dtype=np.float64) - pos.ravel()
        if np.linalg.norm(err) < tol:
            break
        jac = jac.reshape(6, model.nv)
        step = jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(6), err)
        q = np.clip(q + step, lo, hi)
    return q
