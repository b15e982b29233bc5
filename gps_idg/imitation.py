"""`python -m gps_idg.imitation RUN_DIR`: the network against its teachers at a run's checkpoint.

    python -m gps_idg.imitation RUN_DIR [--out FILE.json]

For a run of a network policy (mdgps, mdgps_idg), reads `config.json`, `results.json` (the seed)
and `checkpoint.pt` (the state after the last finished iteration: the local controllers of its
C-step, which the network was fitted to in its S-step, and the network) and rolls out both
without noise (and without a disturbance) on every training condition. Per condition:

- `teacher_success`, `network_success`, `teacher_final_distance`, `network_final_distance`: as
  the GPS stage's evaluation (`local_success` and `train_success` of results.json);
- `action_error_median`, `action_error_max`, `action_error_max_step`: the S-step's own error
  measure along the teacher's noiseless path, (pi(x_t) - u_t)' P_t (pi(x_t) - u_t) with u_t the
  teacher's mean action and P_t its precision inv(pol_covar_t): where the network's copy is
  worst on the states the teacher visits;
- peg insertion only: `teacher_contact_step`, `teacher_contact_offset`, `network_contact_step`,
  `network_contact_offset`: the first step at which the peg comes down to the table top (or into
  the hole) and the lateral distance (m) of its bottom from the hole axis then
  (`envs.peg_insertion.table_contact`); an offset above the 5 mm clearance means the peg landed
  on the table and slid in (or stopped on the rim). `teacher_final_speed`,
  `network_final_speed`, `teacher_final_offset`, `network_final_offset`: how far the peg bottom
  moves per step over the last 20 steps (m, mean) and its lateral distance (m) from the hole axis
  at the end (`envs.peg_insertion.final_motion`): a failed rollout whose peg ends slow on the
  table, centimetres off the axis, is held there by its policy.

Prints a table and writes `imitation.json` (RUN_DIR/imitation.json unless `--out`). Bad input
(no run directory, no checkpoint, a run without a network) exits 2 with one line `error: ...`.
docs/gps.md uses it to explain where networks lose conditions that their teachers win.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["load_gps", "compare", "main"]


class ImitationError(Exception):
    """Bad input to the imitation command (reported as one line, exit 2)."""


def load_gps(run_dir: str | Path) -> Any:
    """The GPS loop of a run directory, restored from its checkpoint (a network policy run)."""
    from gps_idg import checkpoint
    from gps_idg.config import ConfigError, from_dict
    from gps_idg.experiment import ExperimentConfig
    from gps_idg.loop.gps import GPS

    run_dir = Path(run_dir)
    for name in ("config.json", "results.json", "checkpoint.pt"):
        if not (run_dir / name).is_file():
            raise ImitationError(f"{run_dir}: no {name} (not a finished run directory of gps_idg.run)")
    try:
        config = from_dict(ExperimentConfig, json.loads((run_dir / "config.json").read_text()))
    except (ConfigError, ValueError) as err:
        raise ImitationError(f"{run_dir / 'config.json'}: {err}") from None
    if config.gps is None or config.gps.algorithm not in ("mdgps", "mdgps_idg"):
        raise ImitationError(f"{run_dir}: not a network policy run (needs gps.algorithm mdgps or mdgps_idg)")
    seed = int(json.loads((run_dir / "results.json").read_text())["seed"])
    gps = GPS(config.gps, config.task, seed=seed)
    gps.load_state_dict(checkpoint.read_state(run_dir / "checkpoint.pt")["gps"])
    return gps


def compare(gps: Any) -> list[dict]:
    """The per-condition records of the module docstring for a restored GPS loop."""
    from gps_idg import sampling
    from gps_idg.loop.metrics import _metrics

    teachers = gps.local.controllers
    runs = {"teacher": sampling.sample_noiseless(gps.envs, teachers),
            "network": sampling.sample_noiseless(gps.envs, gps.network_controller(gps.observation))}
    X = runs["teacher"].X[:, 0]  # [M, T, dX]
    u_teacher = np.einsum("mtux,mtx->mtu", teachers.K, X) + teachers.k
    u_network = gps.policy.act(0, gps.observation(X))  # the mean (the policy is stationary)
    e = u_network - u_teacher
    error = np.einsum("mtu,mtuv,mtv->mt", e, teachers.inv_pol_covar, e)
    metrics = {who: _metrics(gps.envs, s) for who, s in runs.items()}
    records = []
    for m, condition in enumerate(gps.task.train_conditions):
        r: dict[str, Any] = {"condition": int(condition)}
        for who in runs:
            r[f"{who}_success"] = bool(metrics[who]["success"][m])
            r[f"{who}_final_distance"] = float(metrics[who]["distance"][m])
        r.update(action_error_median=float(np.median(error[m])), action_error_max=float(error[m].max()),
                 action_error_max_step=int(error[m].argmax()))
        records.append(r)
    if gps.task.env == "peg_insertion":
        from gps_idg.envs.peg_insertion import final_motion, table_contact

        for who, s in runs.items():
            step, offset = table_contact(s.X_all[:, 0])  # x_0 .. x_T [M, T+1, dX]
            speed, final_offset = final_motion(s.X_all[:, 0])
            for m, r in enumerate(records):
                r[f"{who}_contact_step"] = int(step[m])
                r[f"{who}_contact_offset"] = None if step[m] < 0 else float(offset[m])
                r[f"{who}_final_speed"] = float(speed[m])
                r[f"{who}_final_offset"] = float(final_offset[m])
    return records


def _table(records: list[dict]) -> str:
    contact = "teacher_contact_step" in records[0]
    head = ("cond  teacher ok  dist (m)  network ok  dist (m)  action err med / max (step)"
            + ("  contact step / offset (mm) teacher | network  network at the end: mm/step / offset (mm)"
               if contact else ""))
    lines = [head]
    for r in records:
        line = (f"{r['condition']:4d}  {str(r['teacher_success']):>10s}  {r['teacher_final_distance']:8.3f}  "
                f"{str(r['network_success']):>10s}  {r['network_final_distance']:8.3f}  "
                f"{r['action_error_median']:8.2f} / {r['action_error_max']:7.1f} ({r['action_error_max_step']:3d})")
        if contact:
            def at(who):
                off = r[f"{who}_contact_offset"]
                return f"{r[f'{who}_contact_step']:3d} / " + ("   -" if off is None else f"{1000 * off:5.1f}")
            line += (f"  {at('teacher')} | {at('network')}  {1000 * r['network_final_speed']:6.2f} / "
                     f"{1000 * r['network_final_offset']:5.1f}")
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    ap = argparse.ArgumentParser(prog="python -m gps_idg.imitation", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="a run directory of gps_idg.run with a network policy")
    ap.add_argument("--out", default=None, help="JSON output (default RUN_DIR/imitation.json)")
    args = ap.parse_args(argv)
    try:
        gps = load_gps(args.run_dir)
    except ImitationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from gps_idg import checkpoint

    records = compare(gps)
    result = {"run_dir": str(args.run_dir), "iteration": int(gps.iteration_index), "conditions": records,
              "teacher_success_rate": float(np.mean([r["teacher_success"] for r in records])),
              "network_success_rate": float(np.mean([r["network_success"] for r in records]))}
    out = Path(args.out) if args.out else Path(args.run_dir) / "imitation.json"
    checkpoint.atomic_write_json(out, result)
    print(f"network against its teachers after {gps.iteration_index} iterations (noiseless rollouts)")
    print(_table(records))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
