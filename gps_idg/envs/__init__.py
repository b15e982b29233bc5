"""MuJoCo tasks of gps_idg as dm-control environments with a disturbance channel.

    env = gps_idg.envs.make('peg_insertion', condition=0, seed=0)
    env = gps_idg.envs.make('youbot', condition=1, conditions='four')
    env = gps_idg.envs.gym_make('peg_insertion', condition=0)  # Gymnasium API

Rendering needs an OpenGL backend chosen before dm_control is imported, e.g. MUJOCO_GL=egl
for headless machines. See docs/envs.md for states, conditions and dynamics.
"""

from __future__ import annotations

from gps_idg.envs import peg_insertion, youbot
from gps_idg.envs.base import GpsEnvironment, Linearization

_TASKS = {
    'peg_insertion': peg_insertion.make,
    'youbot': youbot.make,
}

__all__ = ['GpsEnvironment', 'Linearization', 'make', 'names', 'gym_make']


def names() -> list[str]:
    """Names of the registered tasks."""
    return sorted(_TASKS)


def make(name: str, condition: int = 0, seed: int | None = None, **options) -> GpsEnvironment:
    """The environment of task `name` in condition `condition`.

    Args:
        name: one of `names()`.
        condition: condition index: 0 .. env.num_conditions - 1 are training conditions, the
            indices in env.held_out_conditions are held out.
        seed: seed of the task's numpy Generator (reset noise); same seed, same episodes.
        **options: task options (see peg_insertion.make and youbot.make).
    """
    if name not in _TASKS:
        raise ValueError(f'unknown task {name!r}; tasks: {names()}')
    return _TASKS[name](condition=condition, seed=seed, **options)


def gym_make(name: str, condition: int = 0, render_mode: str | None = None, **options):
    """The task as a Gymnasium environment (`gps_idg.envs.gym.GpsGymEnv`; docs/envs.md).

    Importing `gps_idg.envs.gym` also registers the ids 'gps_idg/<name>-v0' with gymnasium.
    """
    from gps_idg.envs.gym import gym_make as _gym_make

    return _gym_make(name, condition, render_mode=render_mode, **options)
