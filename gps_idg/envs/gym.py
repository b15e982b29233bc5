"""The gps_idg tasks as Gymnasium environments, for other RL libraries.

    env = gps_idg.envs.gym_make('peg_insertion', condition=0)      # or gymnasium.make(
    obs, info = env.reset(seed=0)                                   #   'gps_idg/peg_insertion-v0')
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

- observation: the GPS state x [dX] (float64; peg 26: joint angles, velocities, end-effector
  points and their velocities; youBot 6: pose and velocities), plus, for a task with a goal (the
  youBot), the goal's (x, y) minus the base's (x, y) (so one policy can serve several goals);
- action: the torques u [dU] (float64), bounded by the actuator range where the model declares
  one (the youBot's +-2 N m); elsewhere the box is unbounded, as the peg's torques are;
- reward: the dm-control task's reward, minus the distance to the target (m);
- episodes: T control steps, then `truncated` (there is no terminal state); `info` holds the
  current `distance` (m) and, at the last step, `success`;
- `reset(seed=...)` seeds the task's reset noise (the `init_noise` option; none by default, so
  every episode starts at the condition's nominal state);
- `render()` (render_mode 'rgb_array'): a 240 x 320 frame from the task's video camera.

The disturbance input v and the derivatives stay on the underlying `GpsEnvironment` (`.unwrapped
.gps_env`).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from gps_idg.envs import base

__all__ = ["GpsGymEnv", "gym_make", "register_all"]


class GpsGymEnv(gymnasium.Env):
    """A `GpsEnvironment` behind the Gymnasium API (module docstring).

    Args:
        name: task name (`gps_idg.envs.names()`).
        condition: the task's condition index.
        render_mode: None or 'rgb_array'.
        **options: task options of `gps_idg.envs.make` (e.g. T, init_noise).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, name: str = "peg_insertion", condition: int = 0, render_mode: str | None = None,
                 **options: Any):
        from gps_idg import envs

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.gps_env: base.GpsEnvironment = envs.make(name, condition=condition, **options)
        env = self.gps_env
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / env.dt))}
        goal = getattr(env, "goal", None)
        self._goal = None if goal is None else np.asarray(goal, dtype=np.float64)[:2]
        dO = env.dX + (0 if self._goal is None else 2)
        self.observation_space = spaces.Box(-np.inf, np.inf, (dO,), np.float64)
        low, high = env.action_bounds
        self.action_space = spaces.Box(low, high, (env.dU,), np.float64)
        self._steps = 0

    def _obs(self) -> np.ndarray:
        x = self.gps_env.state()
        if self._goal is None:
            return x.astype(np.float64)
        return np.concatenate([x, self._goal - x[:2]]).astype(np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # The task's reset noise from the Gymnasium generator: the same seed, the same episode.
        self.gps_env.task._rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        self.gps_env.reset()
        self._steps = 0
        obs = self._obs()
        return obs, {"distance": float(self._distance())}

    def _distance(self) -> float:
        return float(-self.gps_env.task.get_reward(self.gps_env.physics))

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(self.gps_env.dU)
        ts = self.gps_env.step(action)
        self._steps += 1
        obs = self._obs()
        truncated = bool(ts.last())
        info: dict[str, Any] = {"distance": self._distance()}
        if truncated:
            x = np.stack([self.gps_env.state()] * 2)
            info["success"] = bool(np.asarray(self.gps_env.metrics(x)["success"]))
        return obs, float(ts.reward), False, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        env = self.gps_env
        return env.render(height=240, width=320, camera_id=env.video_camera)

    def close(self) -> None:
        pass


def gym_make(name: str, condition: int = 0, render_mode: str | None = None, **options: Any) -> gymnasium.Env:
    """The Gymnasium environment of task `name` in condition `condition` (module docstring):
    ``gymnasium.make('gps_idg/<name>-v0', ...)``, so it carries its spec (Gymnasium's usual
    wrappers around a `GpsGymEnv`; ``.unwrapped`` is the adapter)."""
    from gps_idg import envs

    if name not in envs.names():
        raise ValueError(f"unknown task {name!r}; tasks: {envs.names()}")
    return gymnasium.make(f"gps_idg/{name}-v0", condition=condition, render_mode=render_mode, **options)


def register_all() -> None:
    """Register 'gps_idg/<name>-v0' for every task with gymnasium (kwargs: condition, options)."""
    from gps_idg import envs

    for name in envs.names():
        env_id = f"gps_idg/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="gps_idg.envs.gym:GpsGymEnv", kwargs={"name": name},
                               disable_env_checker=True)


register_all()
