"""`python -m gps_idg.evaluate RUN_DIR`: evaluate a run's trained policy, optionally under attack.

    python -m gps_idg.evaluate RUN_DIR [--conditions C ...] [--noise] [--rollouts N]
                               [--adversary GAMMA [--random-disturbance]] [--video FILE.mp4]
                               [--seed N] [--out FILE.json]

Reads the run directory alone: `config.json` (task, horizon, cost, exploration noise) and
`policy.pt` (the network, `gps_idg.export`); with `--adversary`, `robustness_partial.pt` (the
adversaries of the gamma sweep). Per condition it runs the noiseless rollout of the policy's
mean action (the rollout the GPS stage evaluates: on the same conditions it gives the final
distances and costs of results.json exactly), and with `--noise` `--rollouts N` further rollouts
with the policy's own Gaussian noise (the GPS stage's smoothed noise times sqrt(var)).

- `--conditions`: condition indices (any the task has: peg 0..7, youBot 0..5), or the words
  `train` / `heldout` for the run's own; default: the run's training and held-out conditions
  (with `--adversary`: the training conditions).
- `--adversary GAMMA`: add the disturbance v of that gamma's best trained adversary (training
  conditions only: the adversaries were trained there). `--random-disturbance` replaces it by
  smoothed Gaussian torques with, per condition, the same energy sum_t |v_t|^2 as the trained
  adversary's noiseless attack (drawn from `--seed`).
- `--video FILE.mp4`: render every condition's noiseless rollout, one after the other.
- `--seed`: seed of the noisy rollouts and the random disturbance (default: the run's seed).

Prints a table (per condition: success, final distance, cost, and the noisy rollouts' success
rate) and writes `evaluation.json` (RUN_DIR/evaluation.json unless `--out`; keys in
docs/evaluate.md). Bad input (no run directory, no policy.pt, a condition the task does not
have, a gamma that was not swept) exits 2 with one line `error: ...`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["main", "EvaluateError", "load_run", "evaluate"]

RANDOM_SMOOTH = 2.0
"""Standard deviation (control steps) of the Gaussian filter of `--random-disturbance`."""
NOISE_STREAM = 5
"""Stream of the noisy rollouts: np.random.default_rng([seed, NOISE_STREAM])."""
RANDOM_STREAM = 6
"""Stream of the random disturbance: np.random.default_rng([seed, RANDOM_STREAM, condition])."""


class EvaluateError(Exception):
    """Bad input to the evaluate command (reported as one line, exit 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise EvaluateError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m gps_idg.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("run_dir", help="a run directory of gps_idg.run (config.json, policy.pt)")
    p.add_argument("--conditions", nargs="+", default=None,
                   help="condition indices, or 'train' / 'heldout' (default: both of the run's sets)")
    p.add_argument("--noise", action="store_true", help="add noisy rollouts with the policy's own noise")
    p.add_argument("--rollouts", type=int, default=None,
                   help="noisy rollouts per condition with --noise (default: the run's gps.eval_noisy_rollouts)")
    p.add_argument("--adversary", type=float, default=None, metavar="GAMMA",
                   help="attack with the trained adversary of this swept gamma")
    p.add_argument("--random-disturbance", action="store_true",
                   help="with --adversary: random torques of the adversary's energy instead")
    p.add_argument("--video", default=None, metavar="FILE.mp4", help="render the noiseless rollouts")
    p.add_argument("--seed", type=int, default=None, help="seed of the noise draws (default: the run's)")
    p.add_argument("--out", default=None, help="where to write the JSON (default RUN_DIR/evaluation.json)")
    return p


# ------------------------------------------------------------------------------------ loading
def load_run(run_dir: str | Path) -> tuple[Any, dict, Any]:
    """(ExperimentConfig, policy.pt payload, GaussianMLPPolicy) of a run directory."""
    from gps_idg import export
    from gps_idg.config import ConfigError, from_dict, to_dict
    from gps_idg.experiment import ExperimentConfig

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise EvaluateError(f"{run_dir}: no such run directory")
    if not (run_dir / "config.json").is_file():
        raise EvaluateError(f"{run_dir}: no config.json (not a run directory of gps_idg.run)")
    if not (run_dir / "policy.pt").is_file():
        raise EvaluateError(f"{run_dir}: no policy.pt (written at the end of a GPS stage with a "
                            "network policy: mdgps or mdgps_idg)")
    try:
        config = from_dict(ExperimentConfig, json.loads((run_dir / "config.json").read_text()))
    except (ConfigError, ValueError) as err:
        raise EvaluateError(f"{run_dir / 'config.json'}: {err}") from None
    try:
        payload = export.load_payload(run_dir / "policy.pt")
    except Exception as err:  # a truncated or foreign file
        raise EvaluateError(f"{run_dir / 'policy.pt'}: cannot load it ({err})") from None
    if payload["task"] != to_dict(config.task):
        raise EvaluateError(f"{run_dir}: policy.pt was trained on another task than config.json's")
    return config, payload, export.load_policy(payload)


def _conditions(task: Any, given: Sequence[str] | None) -> list[int]:
    from gps_idg.tasks import make_envs

    probe = make_envs(task, task.train_conditions[:1], 0)[0]
    known = sorted(set(range(probe.num_conditions)) | set(probe.held_out_conditions))
    if not given:
        return list(task.train_conditions) + list(task.heldout_conditions)
    out: list[int] = []
    for item in given:
        if item in ("train", "heldout"):
            out += list(task.train_conditions if item == "train" else task.heldout_conditions)
            continue
        try:
            c = int(item)
        except ValueError:
            raise EvaluateError(f"--conditions: {item!r} is not a condition index, 'train' or 'heldout'") from None
        if c not in known:
            raise EvaluateError(f"--conditions: {task.env} has no condition {c} (it has {known[0]}..{known[-1]})")
        out.append(c)
    if not out:
        raise EvaluateError("--conditions: no condition given (the run has no held-out conditions?)")
    return list(dict.fromkeys(out))


def _groups(task: Any, conditions: Sequence[int]) -> list[list[int]]:
    """The batches to simulate: the run's whole training set and whole held-out set where any of
    theirs is asked for (the GPS stage evaluates them as these batches, and the float32 network's
    arithmetic depends on the batch), then the other conditions."""
    groups, wanted = [], set(conditions)
    for part in (task.train_conditions, task.heldout_conditions):
        if wanted & set(part):
            groups.append(list(part))
    rest = [c for c in conditions if c not in set(task.train_conditions) | set(task.heldout_conditions)]
    if rest:
        groups.append(rest)
    return groups


def _adversary(run_dir: Path, config: Any, gamma: float) -> dict:
    """The stored best adversary (K, k, bound per training condition) of a swept gamma."""
    from gps_idg import checkpoint

    path = run_dir / "robustness_partial.pt"
    if not path.is_file():
        raise EvaluateError(f"{run_dir}: no robustness_partial.pt (the run has no robustness sweep)")
    results = checkpoint.load(path)["results"]
    gammas = sorted(float(r["gamma"]) for r in results)
    match = [r for r in results if math.isclose(float(r["gamma"]), gamma, rel_tol=1e-9)]
    if not match:
        raise EvaluateError(f"--adversary: gamma {gamma:g} was not swept (swept: "
                            f"{', '.join(f'{g:g}' for g in gammas)})")
    if "adversary" not in match[0]:
        raise EvaluateError(f"--adversary: {path} keeps no adversary controllers (a sweep from "
                            "before they were stored; rerun the robustness stage)")
    return match[0]["adversary"]


# ------------------------------------------------------------------------------------ evaluation
def _open_loop(V: np.ndarray):
    """A sampler controller that plays the schedule V [M, T, dV] whatever the state."""

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        return np.broadcast_to(V[:, None, t], x.shape[:-1] + (V.shape[-1],))

    return act


def _linear_attack(adv: dict, rows: Sequence[int]):
    """The clipped mean action of the stored adversary on the training-condition rows `rows`."""
    from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

    K, k = np.asarray(adv["K"])[list(rows)], np.asarray(adv["k"])[list(rows)]
    eye = np.broadcast_to(np.eye(K.shape[-2]), K.shape[:-1] + (K.shape[-2],))
    controllers = LinearGaussianPolicy(K, k, eye)  # only the mean is used
    bound = None if adv.get("bound") is None else np.asarray(adv["bound"])

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        v = controllers.act(t, x, None)
        return v if bound is None else np.clip(v, -bound, bound)

    return act


def evaluate(config: Any, policy: Any, conditions: Sequence[int], *, noisy_rollouts: int = 0,
             adversary: dict | None = None, random_disturbance: bool = False, seed: int = 0,
             keep_states: bool = False) -> dict:
    """Evaluate `policy` on `conditions`; returns {condition: record} (and the states with
    `keep_states`). See the module docstring; `adversary` is `_adversary`'s dict."""
    from threadpoolctl import threadpool_limits

    from gps_idg import sampling
    from gps_idg.loop.expansion import total_costs
    from gps_idg.loop.metrics import _metrics, rollout_metrics
    from gps_idg.tasks import Observation, build_cost, make_envs

    task = config.task
    out: dict[int, dict] = {}
    for group in _groups(task, conditions):
        envs = make_envs(task, group, config.seed)
        cost_fns = [build_cost(task, env) for env in envs]
        observation = Observation.for_envs(task, envs)

        def controller(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
            return policy.act(t, observation(x), noise)

        attack = None
        if adversary is not None:
            rows = [list(task.train_conditions).index(c) for c in group]
            attack = _linear_attack(adversary, rows)
        with threadpool_limits(limits=1, user_api="blas"):
            clean = sampling.sample_noiseless(envs, controller, adversary=attack)
            if random_disturbance:
                energy = np.sum(clean.V[:, 0] ** 2, axis=(-1, -2))  # [M] the adversary's attack
                from gps_idg.stages.trajopt_eval import matched_random_disturbance

                V = np.stack([matched_random_disturbance(np.random.default_rng([seed, RANDOM_STREAM, c]),
                                                         clean.T, envs[0].dV, float(e), RANDOM_SMOOTH)
                              for c, e in zip(group, energy)])
                attack = _open_loop(V)
                clean = sampling.sample_noiseless(envs, controller, adversary=attack)
            metrics = _metrics(envs, clean)
            cost = total_costs(cost_fns, clean)[:, 0]
            noisy = None
            if noisy_rollouts > 0:
                rng = np.random.default_rng([seed, NOISE_STREAM, *group])
                samples = sampling.sample(envs, controller, noisy_rollouts, rng, config.gps.noise,
                                          adversary=attack, adversary_noise=sampling.NoiseConfig(scale=0.0))
                noisy = (rollout_metrics(envs, samples), total_costs(cost_fns, samples))
        for m, c in enumerate(group):
            if c not in conditions:
                continue
            rec = {"condition": c,
                   "set": ("train" if c in task.train_conditions else
                           "heldout" if c in task.heldout_conditions else "new"),
                   "success": bool(metrics["success"][m]), "final_distance": float(metrics["distance"][m]),
                   "cost": float(cost[m]),
                   "disturbance_energy": float(np.sum(clean.V[m, 0] ** 2))}
            if noisy is not None:
                nm, nc = noisy
                rec.update({"noisy_success_rate": float(nm["success"][m].mean()),
                            "noisy_final_distance": float(nm["distance"][m].mean()),
                            "noisy_cost": float(nc[m].mean())})
            if keep_states:
                rec["states"] = clean.X_all[m, 0]
            out[c] = rec
    return {c: out[c] for c in conditions}


def _table(records: Sequence[dict], noisy: bool) -> str:
    head = f"{'condition':>9} {'set':>7} {'success':>7} {'final distance (m)':>18} {'cost':>12}"
    if noisy:
        head += f" {'noisy success':>13} {'noisy distance':>14}"
    lines = [head]
    for r in records:
        line = (f"{r['condition']:>9} {r['set']:>7} {('yes' if r['success'] else 'no'):>7} "
                f"{r['final_distance']:>18.4f} {r['cost']:>12.4g}")
        if noisy:
            line += f" {r['noisy_success_rate']:>13.2f} {r['noisy_final_distance']:>14.4f}"
        lines.append(line)
    rate = np.mean([r["success"] for r in records])
    lines.append(f"success rate {rate:.2f} over {len(records)} conditions; mean final distance "
                 f"{np.mean([r['final_distance'] for r in records]):.4f} m")
    return "\n".join(lines)


def _video(config: Any, records: dict, path: str) -> dict:
    from gps_idg import media
    from gps_idg.tasks import make_envs

    frames, fps = [], None
    for c, rec in records.items():
        env = make_envs(config.task, [c], config.seed)[0]
        frames.append(media.render_states(env, rec["states"], *media.EVAL_VIDEO_SIZE))
        fps = 1.0 / float(env.dt)
    frames = np.concatenate(frames)
    media.write_video(path, frames, fps)
    return {"path": str(path), "frames": int(len(frames)), "height": int(frames.shape[1]),
            "width": int(frames.shape[2]), "fps": fps, "conditions": list(records)}


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        args = _parser().parse_args(argv)
        run_dir = Path(args.run_dir)
        config, payload, policy = load_run(run_dir)
        given = args.conditions if args.conditions or args.adversary is None else ["train"]
        conditions = _conditions(config.task, given)
        if args.rollouts is not None and not args.noise:
            raise EvaluateError("--rollouts: only with --noise (without noise every rollout is the same)")
        rollouts = (config.gps.eval_noisy_rollouts if args.rollouts is None else args.rollouts) if args.noise else 0
        if args.noise and rollouts < 1:
            raise EvaluateError(f"--rollouts: must be >= 1 with --noise, got {rollouts}")
        if args.random_disturbance and args.adversary is None:
            raise EvaluateError("--random-disturbance: needs --adversary GAMMA (it takes that attack's energy)")
        adversary = None
        if args.adversary is not None:
            outside = [c for c in conditions if c not in config.task.train_conditions]
            if outside:
                raise EvaluateError(f"--adversary: the adversaries were trained on the training conditions "
                                    f"{list(config.task.train_conditions)}, not on {outside}")
            adversary = _adversary(run_dir, config, args.adversary)
        if args.video is not None and not args.video.endswith(".mp4"):
            raise EvaluateError(f"--video: {args.video!r} must end with .mp4")
    except EvaluateError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    seed = config.seed if args.seed is None else args.seed
    records = evaluate(config, policy, conditions, noisy_rollouts=rollouts, adversary=adversary,
                       random_disturbance=args.random_disturbance, seed=seed,
                       keep_states=args.video is not None)
    video = _video(config, records, args.video) if args.video is not None else None
    rows = [{k: v for k, v in r.items() if k != "states"} for r in records.values()]
    attack = ("none" if adversary is None else
              f"random (energy of gamma {args.adversary:g})" if args.random_disturbance else
              f"adversary gamma {args.adversary:g}")
    result = {
        "run_dir": str(run_dir), "experiment": payload["experiment"], "env": payload["env"],
        "policy_iteration": payload["iteration"], "seed": seed, "attack": attack,
        "adversary_gamma": args.adversary, "random_disturbance": bool(args.random_disturbance),
        "noisy_rollouts": rollouts, "conditions": rows,
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "mean_final_distance": float(np.mean([r["final_distance"] for r in rows])),
        "mean_cost": float(np.mean([r["cost"] for r in rows])),
    }
    if rollouts:
        result["noisy_success_rate"] = float(np.mean([r["noisy_success_rate"] for r in rows]))
    if video is not None:
        result["video"] = video
    from gps_idg import checkpoint

    out = Path(args.out) if args.out else run_dir / "evaluation.json"
    checkpoint.atomic_write_json(out, result)
    print(f"{payload['experiment']} ({payload['env']}), policy after iteration {payload['iteration']}, "
          f"attack: {attack}")
    print(_table(rows, bool(rollouts)))
    print(f"wrote {out}" + (f" and {video['path']}" if video else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
