"""KUKA youBot mecanum base driving to a goal (the seed paper's iDG task).

Dynamics (seed paper, q = [x, y, theta] in the world frame, tau the 4 wheel torques):

    M q'' + B(theta)^T S f = B(theta)^T tau / r,      phi' = B(theta) q' / r,

with M = diag(m11, m11, m33) (no centre-of-mass offset, so C = 0), S = diag(sign(phi'_i)), f the
wheel friction forces (N, at the rim) and

    B(theta) = [[-(c - s), -(c + s), k],
                [-(c + s),  (c - s), k],
                [ (c - s),  (c + s), k],
                [ (c + s), -(c - s), k]],  c = cos(theta), s = sin(theta), k = -sqrt(2) l sin(zeta),

zeta = pi/4 - alpha, alpha = atan2(b, a), l = sqrt(a^2 + b^2), so k = -(a - b) = -0.045 m.
phi' = B q' / r is the no-slip kinematics of this wheel layout (WHEEL_POSITIONS, SPIN_AXES,
ROLLER_AXES); tests derive it from that geometry. The generalised force B^T tau / r is the
power-conjugate of the wheel speeds (tau . phi' = Q . q').

In MuJoCo each wheel torque is an actuator with a site transmission at the base frame and the
constant gear [B_i1(0), B_i2(0), 0, 0, 0, k] / r, which is B(theta)^T / r in world coordinates.
Wheel friction is smooth Coulomb friction, tau_f,i = -r f_i tanh(phi'_i / phi_s), applied through
four more actuators of the same transmission whose controls the physics sets before every physics
substep (zero-order hold over the 0.02 s substep; `WheelFriction`). Linearisation chains
mjd_transitionFD over the substeps and adds the friction's analytic state Jacobian, so the
Jacobians are those of exactly the map `step_state` computes.

GPS state (dX = 6): [x, y, theta, x', y', theta'] (m, m, rad, m/s, m/s, rad/s). Action: 4 wheel
torques (N m, bounded +-2), disturbance: 4 wheel torques added to them. Control step 0.1 s
(5 Euler steps of 0.02 s), T = 150 (15 s episodes). Start at the arena centre at rest, heading 0.
Goals (m): 0 far-left (1.5, 1.5), 1 far-right (1.5, -1.5), 2 near-left (-1.5, 1.5),
3 near-right (-1.5, -1.5), 4 far-centre (1.8, 0), 5 left-centre (0, 1.8); x points forward (far),
y to the left. conditions='two' (default, the paper): training 0, 1, held out 2..5;
conditions='four': training 0..3, held out 4, 5.
"""

from __future__ import annotations

import importlib.resources
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from gps_idg.envs import base

# Measured values of the original experiments.
BASE_MASS = 22.0  # (kg)
WHEEL_MASS = 0.4  # (kg)
WHEEL_RADIUS = 0.05  # (m)
BASE_YAW_INERTIA = 3.683  # (kg m^2)
WHEEL_SPIN_INERTIA = 0.0152  # (kg m^2)
HALF_WHEELBASE = 0.19  # (m) a
HALF_TRACK = 0.145  # (m) b
WHEEL_FRICTION = 1.0  # (N) Coulomb friction force per wheel at the rim

ALPHA = np.arctan2(HALF_TRACK, HALF_WHEELBASE)  # (rad)
ZETA = np.pi / 4 - ALPHA  # (rad)
MOUNTING_DISTANCE = np.hypot(HALF_WHEELBASE, HALF_TRACK)  # (m) l
YAW_COLUMN = -np.sqrt(2.0) * MOUNTING_DISTANCE * np.sin(ZETA)  # (m) k = -(a - b)
_WHEEL_EFFECTIVE_MASS = WHEEL_MASS + WHEEL_SPIN_INERTIA / WHEEL_RADIUS ** 2  # (kg)
M11 = BASE_MASS + 4.0 * _WHEEL_EFFECTIVE_MASS  # (kg) = m22
M33 = BASE_YAW_INERTIA + 8.0 * _WHEEL_EFFECTIVE_MASS * (MOUNTING_DISTANCE * np.sin(ZETA)) ** 2
MASS_MATRIX = np.diag([M11, M11, M33])  # M in (kg, kg, kg m^2)

# Wheel layout in the base frame (x forward, y left): 1 front-left, 2 rear-left, 3 rear-right,
# 4 front-right. SPIN_AXES give the positive wheel rotation (right-hand rule); ROLLER_AXES the
# direction of the roller axis at the ground contact (no slip along it).
WHEEL_POSITIONS = np.array([[HALF_WHEELBASE, HALF_TRACK], [-HALF_WHEELBASE, HALF_TRACK],
                            [-HALF_WHEELBASE, -HALF_TRACK], [HALF_WHEELBASE, -HALF_TRACK]])
SPIN_AXES = np.array([[0.0, -1.0], [0.0, -1.0], [0.0, 1.0], [0.0, 1.0]])
ROLLER_AXES = np.array([[1.0, 1.0], [1.0, -1.0], [1.0, 1.0], [1.0, -1.0]]) / np.sqrt(2.0)

FRICTION_SMOOTHING = 1.0  # (rad/s) wheel speed scale of the tanh Coulomb friction
TORQUE_LIMIT = 2.0  # (N m) bound of each wheel torque action
GOAL_RADIUS = 0.1  # (m) success radius around the goal
_PHYSICS_TIMESTEP = 0.02  # (seconds)
_CONTROL_TIMESTEP = 0.1  # (seconds)
_DEFAULT_T = 150  # control steps per episode (15 s)
GOALS = np.array([  # (m) goal (x, y) of each condition
    [1.5, 1.5], [1.5, -1.5], [-1.5, 1.5], [-1.5, -1.5], [1.8, 0.0], [0.0, 1.8],
])
GOAL_NAMES = ('far-left', 'far-right', 'near-left', 'near-right', 'far-centre', 'left-centre')
CONDITION_SETS = {'two': 2, 'four': 4}  # name -> number of training conditions
WHEELS = ('wheel_1', 'wheel_2', 'wheel_3', 'wheel_4')


def mecanum_matrix(theta) -> np.ndarray:
    """B(theta) [..., 4, 3] of the seed paper (wheel speeds phi' = B q' / r)."""
    c, s = np.cos(theta), np.sin(theta)
    k = np.full(np.shape(theta), YAW_COLUMN)
    return np.stack([np.stack([-(c - s), -(c + s), k], -1),
                     np.stack([-(c + s), (c - s), k], -1),
                     np.stack([(c - s), (c + s), k], -1),
                     np.stack([(c + s), -(c - s), k], -1)], -2)


def mecanum_matrix_derivative(theta) -> np.ndarray:
    """dB/dtheta [..., 4, 3]."""
    c, s = np.cos(theta), np.sin(theta)
    z = np.zeros(np.shape(theta))
    return np.stack([np.stack([(c + s), -(c - s), z], -1),
                     np.stack([-(c - s), -(c + s), z], -1),
                     np.stack([-(c + s), (c - s), z], -1),
                     np.stack([(c - s), (c + s), z], -1)], -2)


def wheel_speeds(qpos, qvel) -> np.ndarray:
    """Wheel spin rates phi' = B(theta) q' / r [..., 4] (rad/s).

    Args: qpos [..., 3] poses (m, m, rad), qvel [..., 3] rates (m/s, m/s, rad/s).
    """
    qpos, qvel = np.asarray(qpos), np.asarray(qvel)
    return np.einsum('...ij,...j->...i', mecanum_matrix(qpos[..., 2]), qvel) / WHEEL_RADIUS


def generalised_forces(theta, tau) -> np.ndarray:
    """Q = B(theta)^T tau / r [..., 3] (N, N, N m) of wheel torques tau [..., 4] (N m)."""
    return np.einsum('...ji,...j->...i', mecanum_matrix(theta), np.asarray(tau)) / WHEEL_RADIUS


def friction_torques(phi_dot, coefficient=WHEEL_FRICTION,
                     smoothing=FRICTION_SMOOTHING) -> np.ndarray:
    """Smoothed Coulomb wheel friction -r f tanh(phi' / phi_s) [..., 4] (N m)."""
    return -WHEEL_RADIUS * np.asarray(coefficient) * np.tanh(np.asarray(phi_dot) / smoothing)


def make_model(goal=(1.5, 1.5), friction=WHEEL_FRICTION,
               smoothing=FRICTION_SMOOTHING) -> str:
    """MJCF text of the base with its gears, inertia and friction from this module's constants.

    Args:
        goal: (x, y) metres of the goal marker.
        friction: Coulomb friction force per wheel (N), scalar or [4].
        smoothing: wheel speed scale of the tanh friction (rad/s).
    """
    text = importlib.resources.files('gps_idg.envs').joinpath('assets/youbot.xml')
    root = ET.fromstring(text.read_text())

    def fmt(values) -> str:
        return ' '.join(f'{float(v):.10g}' for v in np.ravel(values))

    root.find('option').set('timestep', fmt(_PHYSICS_TIMESTEP))
    inertial = root.find(".//body[@name='base']/inertial")
    inertial.set('mass', fmt(M11))
    inertial.set('diaginertia', fmt([M33, M33, M33]))
    for name in ('goal', 'goal_box'):
        geom = root.find(f".//geom[@name='{name}']")
        z = float(geom.get('pos').split()[2])
        geom.set('pos', fmt([goal[0], goal[1], z]))
    rows = mecanum_matrix(0.0) / WHEEL_RADIUS
    for i, wheel in enumerate(WHEELS):
        gear = fmt([rows[i, 0], rows[i, 1], 0.0, 0.0, 0.0, rows[i, 2]])
        for suffix in ('', '_disturbance', '_friction'):
            root.find(f".//general[@name='{wheel}{suffix}']").set('gear', gear)
        root.find(f".//general[@name='{wheel}']").set('ctrlrange',
                                                      fmt([-TORQUE_LIMIT, TORQUE_LIMIT]))
    numbers = {'wheel_radius': WHEEL_RADIUS,
               'wheel_friction': np.broadcast_to(np.asarray(friction, float), (4,)),
               'friction_smoothing': smoothing}
    for name, value in numbers.items():
        root.find(f".//numeric[@name='{name}']").set('data', fmt(value))
    return ET.tostring(root, encoding='unicode')


class WheelFriction:
    """Substep feedback: sets the friction actuators to -r f tanh(phi' / phi_s) from the state.

    phi' = B(theta) q' / r. Coefficients are read from the model's custom numbers.
    """

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        actuator = mujoco.mjtObj.mjOBJ_ACTUATOR
        self.indices = np.array([mujoco.mj_name2id(model, actuator, f'{w}_friction')
                                 for w in WHEELS])
        self.radius = float(model.numeric('wheel_radius').data[0])
        self.coefficient = np.array(model.numeric('wheel_friction').data, dtype=np.float64)
        self.smoothing = float(model.numeric('friction_smoothing').data[0])
        first = int(self.indices[0])
        contiguous = np.array_equal(self.indices, np.arange(first, first + 4))
        self._target = slice(first, first + 4) if contiguous else self.indices
        self._gain = -self.radius * self.coefficient  # (N m) friction torque at full slip
        self._b = np.full((4, 3), YAW_COLUMN)

    def _speeds(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """B(theta) [4, 3] (a reused buffer) and phi' [4] of the state in `data`."""
        theta = data.qpos[2]
        c, s = math.cos(theta), math.sin(theta)
        b = self._b
        b[0, 0], b[0, 1] = s - c, -(c + s)
        b[1, 0], b[1, 1] = -(c + s), c - s
        b[2, 0], b[2, 1] = c - s, c + s
        b[3, 0], b[3, 1] = c + s, s - c
        return b, (b @ data.qvel) / self.radius

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        phi_dot = self._speeds(data)[1]
        data.ctrl[self._target] = self._gain * np.tanh(phi_dot / self.smoothing)

    def jacobian(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """d tau_f / d [x, y, theta, x', y', theta'] [4, 6]."""
        b, phi_dot = self._speeds(data)
        slope = (-self.radius * self.coefficient / self.smoothing
                 * (1.0 - np.tanh(phi_dot / self.smoothing) ** 2))  # d tau_f / d phi'
        dphi = np.zeros((4, 6))
        dphi[:, 2] = mecanum_matrix_derivative(data.qpos[2]) @ data.qvel / self.radius
        dphi[:, 3:] = b / self.radius
        return slope[:, None] * dphi


class Physics(base.GpsPhysics):
    """Planar base physics with wheel friction applied every substep."""

    @property
    def substep_feedback(self) -> WheelFriction:
        friction = getattr(self, '_friction', None)
        if friction is None or friction.model is not self.model.ptr:
            friction = WheelFriction(self.model.ptr)
            self._friction = friction
        return friction

    def pose(self) -> np.ndarray:
        """[3] x (m), y (m), heading theta (rad)."""
        return self.data.qpos.copy()

    def velocity(self) -> np.ndarray:
        """[3] x' (m/s), y' (m/s), theta' (rad/s) in the world frame."""
        return self.data.qvel.copy()

    def wheel_speeds(self) -> np.ndarray:
        """[4] wheel spin rates phi' (rad/s)."""
        return wheel_speeds(self.data.qpos, self.data.qvel)


class Youbot(base.GpsTask):
    """Episode logic: start at the centre at rest, drive to `goal`; reward = -distance (m)."""

    dU = 4
    dV = 4
    state_dim = 6
    default_camera = 'overhead'
    video_camera = 'track'

    def __init__(self, goal, *, init_noise: float = 0.0, seed: int | None = None):
        super().__init__(np.zeros(6), init_noise=init_noise, seed=seed)
        self.goal = np.array([goal[0], goal[1], 0.0])  # (m, m, rad) target pose x*

    def gps_state(self, physics: Physics, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate([data.qpos, data.qvel])

    def state_jacobian(self, physics: Physics, data: mujoco.MjData) -> np.ndarray:
        return np.eye(6)

    def get_observation(self, physics: Physics):
        obs = base.observation_from_state(self.gps_state(physics, physics.data.ptr),
                                          (('pose', 3), ('velocity', 3)))
        obs['goal'] = self.goal.copy()
        return obs

    def get_reward(self, physics: Physics) -> float:
        return -float(np.linalg.norm(physics.data.qpos[:2] - self.goal[:2]))

    def metrics(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        """distance / min_distance: base position to the goal (m); success: final distance
        below GOAL_RADIUS (0.1 m)."""
        dist = np.linalg.norm(xs[..., :2] - self.goal[:2], axis=-1)
        final = dist[..., -1]
        return {'distance': final, 'min_distance': dist.min(axis=-1),
                'success': final < GOAL_RADIUS}


class YoubotEnvironment(base.GpsEnvironment):
    """GpsEnvironment of the youbot task with its goal for costs."""

    def __init__(self, *args, goal, **kwargs):
        super().__init__(*args, **kwargs)
        self.goal = np.array([goal[0], goal[1], 0.0])  # (m, m, rad) target pose x* for costs
        self.target_state = np.concatenate([self.goal, np.zeros(3)])  # [6] full target state


def make(condition: int = 0, seed: int | None = None, *, goal=None, conditions: str = 'two',
         friction: float = WHEEL_FRICTION, friction_smoothing: float = FRICTION_SMOOTHING,
         init_noise: float = 0.0, T: int = _DEFAULT_T, fd_eps: float = 1e-6,
         fd_centered: bool = False) -> YoubotEnvironment:
    """Youbot environment for one condition.

    Args:
        condition: index into GOALS (see `conditions` for which are training conditions).
        seed: seed of the reset noise.
        goal: (x, y) metres, overrides the condition's goal.
        conditions: 'two' (training goals 0, 1: far-left and far-right, as the paper) or
            'four' (training goals 0..3, the four corners).
        friction: Coulomb friction force per wheel (N); 0 disables friction.
        friction_smoothing: wheel speed scale (rad/s) of the tanh friction.
        init_noise: std of Gaussian noise on the initial pose (m, m, rad) at reset.
        T: control steps per episode.
        fd_eps, fd_centered: finite differences of `linearize`.
    """
    if conditions not in CONDITION_SETS:
        raise ValueError(f'conditions must be one of {sorted(CONDITION_SETS)}, got {conditions!r}')
    if not 0 <= condition < len(GOALS):
        raise ValueError(f'youbot has conditions 0..{len(GOALS) - 1}, got {condition}')
    target = GOALS[condition] if goal is None else np.asarray(goal, dtype=np.float64)
    if target.shape != (2,):
        raise ValueError(f'goal must be (x, y), got {goal!r}')
    physics = Physics.from_xml_string(make_model(target, friction, friction_smoothing))
    task = Youbot(target, init_noise=init_noise, seed=seed)
    num = CONDITION_SETS[conditions]
    return YoubotEnvironment(
        physics, task, n_sub_steps=int(round(_CONTROL_TIMESTEP / _PHYSICS_TIMESTEP)), T=T,
        condition=condition, num_conditions=num, held_out_conditions=tuple(range(num, len(GOALS))),
        fd_eps=fd_eps, fd_centered=fd_centered, goal=target)
