"""The S-step at fixed teachers: can a different fit make the network copy them better?

    python benchmarks/sstep_offline.py --seeds 0-9 --jobs 2          # every variant
    python benchmarks/sstep_offline.py --seeds 0-2 --iterations 9-11 --variants base dagger3
    python benchmarks/sstep_offline.py --experiment peg_robust_idg --variants base teacher_noisy
    python benchmarks/sstep_offline.py --set gps.num_samples=10 --variants base teacher_noisy

In the GPS loop the teachers and the network shape each other, so a change to the S-step changes
the whole chaotic path of a run, and a seed study measures the path, not the fit. This script
holds the teachers fixed. It runs the GPS stage of `experiments/peg_mdgps` (or of another
experiment with a network, `--experiment peg_robust_idg`: robust GPS) for each seed,
keeps every iteration's S-step input (the network before the fit, the states, the local
controllers it copies and the minibatch seed), and then, for each kept iteration, fits the
network again from the same starting point with each variant and rolls the result out without
noise on the training and held-out conditions. The outcome is compared with the teachers' own
(`local_success` of that iteration): "where the teacher succeeds" is the share of (seed,
iteration, condition) triples whose teacher succeeds on which the variant's network does too.

Variants (the fit's settings are those of `SStepConfig` unless named):

- `base`: the loop's own fit (the same seed); it reproduces the run's `train_success`, which the
  script checks.
- `more_compute`: 15,000 Adam steps at lr 1e-3 and 5,000 at 1e-4, minibatches of 200, no weight
  decay (40x the default's gradient evaluations): a lower regression loss.
- `dagger3`: three DAgger rounds after the base fit: the network's noiseless rollouts on the
  training conditions are labelled with the teachers' actions there (K_t x + k_t, the teachers'
  precision), added to the data, and the network is trained on for another S-step.
- `ensemble5`: five fits with different minibatch orders; the policy is their mean (each
  member's own outcome is kept too).
- `equal_trace`: each step's precision rescaled to the same trace (the condition's mean over t),
  so no step's targets dominate the loss.
- `scratch` and `scratch_time`: a fresh network (12,000 steps) without and with t/T appended to
  its input: whether a time-varying network copies the time-varying teachers better.
- `teacher_noisy`: not a fit: the teachers' own rollouts with their exploration noise (8 per
  condition), how robust the copied strategy itself is to perturbations of the size of the
  network's copy error; `teacher_noisy_half`, `teacher_noisy_quarter`: the same with the noise
  scaled by 0.5 and 0.25 (the same draws, scaled).

Prints one row per variant (triples, success, success where the teacher succeeds, share of
(seed, iteration) pairs at 4/4, held-out success, median final regression loss, and the
discordant pairs against `base` where the teacher succeeds) and writes the per-triple rows to
`--out` (JSON). docs/gps.md reports its output. Runs take about 1 minute per seed for the
capture and 1-3 minutes per seed for the variants (2 cores, `--jobs 2`).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import multiprocessing
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = ("base", "more_compute", "dagger3", "ensemble5", "equal_trace", "scratch", "scratch_time",
            "teacher_noisy", "teacher_noisy_half", "teacher_noisy_quarter")
_NOISE_SCALE = {"teacher_noisy": 1.0, "teacher_noisy_half": 0.5, "teacher_noisy_quarter": 0.25}


def _capture(experiment: str, overrides: list[str], seed: int, iterations: list[int]
             ) -> tuple[object, list[dict], list[dict]]:
    """Run the GPS stage of `experiment` (with `--set` style `overrides`) for `seed`; return the
    GPS loop, the S-step inputs of the kept iterations and every iteration's record."""
    from gps_idg.config import apply_overrides, load_experiment
    from gps_idg.loop.gps import GPS

    class Recording(GPS):
        """The GPS loop, keeping the S-step input of the kept iterations."""

        def _s_step(self, X, remember=False):
            if remember and self.iteration_index in iterations:
                probe = np.random.Generator(type(self.rng.bit_generator)())
                probe.bit_generator.state = self.rng.bit_generator.state  # the fit's seed, drawn next
                # (a LinearGaussianPolicy is immutable, so the teachers need no copy)
                self.kept.append(dict(iteration=self.iteration_index, X=X.copy(),
                                      policy=copy.deepcopy(self.policy.state_dict()),
                                      teacher=self.local.controllers, fit_seed=int(probe.integers(2**31))))
            return super()._s_step(X, remember)

    cfg = apply_overrides(load_experiment(str(ROOT / "experiments" / experiment)), overrides)
    gps = Recording(cfg.gps, cfg.task, seed=seed)
    gps.kept = []  # (set before the first iteration, where the first S-step runs)
    records = [gps.iteration() for _ in range(cfg.gps.iterations)]
    return gps, gps.kept, records


def _targets(cap: dict, X: np.ndarray, prc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The teachers' mean actions at X [M, N, T, dX] and their precisions (or `prc` [M, T, dU, dU])."""
    teacher = cap["teacher"]
    P = teacher.inv_pol_covar if prc is None else prc
    return teacher.mean_actions(X), np.broadcast_to(P[:, None], X.shape[:3] + P.shape[-2:])


def _outcome(gps, act_of) -> tuple[list[bool], list[bool]]:
    """Noiseless success on the training and held-out conditions of the controller that
    `act_of(observation)` builds."""
    from gps_idg import sampling
    from gps_idg.loop.metrics import _metrics

    train = _metrics(gps.envs, sampling.sample_noiseless(gps.envs, act_of(gps.observation)))["success"]
    held = _metrics(gps.heldout_envs, sampling.sample_noiseless(gps.heldout_envs, act_of(gps.heldout_observation)))
    return [bool(s) for s in train], [bool(s) for s in held["success"]]


def _mean_policy(policies, time_input: bool = False, T: int = 1):
    """act_of(observation) for the mean of `policies` (with t/T appended where `time_input`)."""
    def act_of(observation):
        def act(t, x, noise):
            o = observation(x)
            if time_input:
                o = np.concatenate([o, np.full(o.shape[:-1] + (1,), t / T)], axis=-1)
            return np.mean([p.act(t, o, None) for p in policies], axis=0)
        return act
    return act_of


def _variant(name: str, gps, cap: dict, seed: int) -> dict:
    """Fit (or, for teacher_noisy, roll out) one variant at one kept iteration."""
    from gps_idg import sampling
    from gps_idg.loop.metrics import rollout_metrics
    from gps_idg.policies.neural import GaussianMLPPolicy

    cfg, pol = gps.config.sstep, gps.policy
    X, T = cap["X"], cap["X"].shape[2]
    if name in _NOISE_SCALE:
        teacher = cap["teacher"]
        rng = np.random.default_rng([seed, cap["iteration"], 5])
        noise = dataclasses.replace(gps.config.noise, scale=_NOISE_SCALE[name] * gps.config.noise.scale)
        noisy = rollout_metrics(gps.envs, sampling.sample(gps.envs, teacher, 8, rng, noise))["success"]
        return {"success": [float(r) for r in np.asarray(noisy, dtype=float).mean(axis=1)], "heldout": None,
                "loss": None}

    def fit(p, X_, prc=None, seed_=cap["fit_seed"], config=cfg, obs=None):
        with np.errstate(invalid="ignore"):
            tgt, P = _targets(cap, X_, prc)
            obs = gps.observation(X_) if obs is None else obs
        good = np.isfinite(X_).all(axis=(-2, -1))  # as the loop: rollouts without samples are left out
        return p.fit(obs[good], tgt[good], P[good], seed=seed_, config=config).final_loss

    if name in ("scratch", "scratch_time"):
        time_input = name == "scratch_time"
        obs = gps.observation(X)
        if time_input:
            tt = np.broadcast_to((np.arange(T) / T)[None, None, :, None], X.shape[:3] + (1,))
            obs = np.concatenate([obs, tt], axis=-1)
        fresh = GaussianMLPPolicy(obs.shape[-1], gps.dU, gps.config.policy, seed=seed)
        loss = fit(fresh, X, seed_=seed * 100 + cap["iteration"], obs=obs,
                   config=dataclasses.replace(cfg, iterations=12000))
        train, held = _outcome(gps, _mean_policy([fresh], time_input, T))
        return {"success": train, "heldout": held, "loss": loss}

    pol.load_state_dict(cap["policy"])
    if name == "ensemble5":
        members, losses = [], []
        for j in range(5):
            pol.load_state_dict(cap["policy"])
            losses.append(fit(pol, X, seed_=cap["fit_seed"] + j))
            members.append(copy.deepcopy(pol))
        train, held = _outcome(gps, _mean_policy(members))
        alone = [_outcome(gps, _mean_policy([m]))[0] for m in members]
        return {"success": train, "heldout": held, "loss": float(np.mean(losses)), "members": alone}
    if name == "more_compute":
        loss = fit(pol, X, config=dataclasses.replace(cfg, iterations=15000, batch_size=200, weight_decay=0.0))
        loss = fit(pol, X, seed_=cap["fit_seed"] + 1,
                   config=dataclasses.replace(cfg, iterations=5000, batch_size=200, weight_decay=0.0, lr=1e-4))
    elif name == "equal_trace":
        P = cap["teacher"].inv_pol_covar
        tr = np.trace(P, axis1=-2, axis2=-1)  # [M, T]
        prc = P * (tr.mean(axis=1, keepdims=True) / tr)[..., None, None]
        loss = fit(pol, X, prc=prc)
    else:  # base, dagger3
        loss = fit(pol, X)
        if name == "dagger3":
            for r in range(3):
                new = sampling.sample_noiseless(gps.envs, gps.network_controller(gps.observation)).X
                if np.all(np.isfinite(new)):
                    X = np.concatenate([X, new], axis=1)
                loss = fit(pol, X, seed_=cap["fit_seed"] + r + 1)
    train, held = _outcome(gps, _mean_policy([pol]))
    return {"success": train, "heldout": held, "loss": loss}


def run_seed(args: tuple[str, list[str], int, list[int], list[str]]) -> list[dict]:
    """Capture one seed and fit every variant at each kept iteration: the per-triple rows."""
    experiment, overrides, seed, iterations, variants = args
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        gps, kept, records = _capture(experiment, overrides, seed, iterations)
        rows = []
        for cap in kept:
            rec = records[cap["iteration"]]
            for name in variants:
                out = _variant(name, gps, cap, seed)
                rows.append({"seed": seed, "iteration": cap["iteration"], "variant": name,
                             "teacher": [bool(s) for s in rec["local_success"]],
                             "loop_network": [bool(s) for s in rec["train_success"]], **out})
        print(f"seed {seed}: done", flush=True)
        return rows


def summary(rows: list[dict]) -> str:
    """The per-variant table of the module docstring."""
    lines = ["| variant | triples | success | where the teacher succeeds | 4/4 | held out | loss (median) "
             "| discordant vs base (variant only / base only) |", "|---|---|---|---|---|---|---|---|"]
    base = {(r["seed"], r["iteration"]): np.array(r["success"]) for r in rows if r["variant"] == "base"}
    for name in dict.fromkeys(r["variant"] for r in rows):
        R = [r for r in rows if r["variant"] == name]
        S = np.array([r["success"] for r in R], dtype=float)
        te = np.array([r["teacher"] for r in R])
        held = [r["heldout"] for r in R if r["heldout"] is not None]
        losses = [r["loss"] for r in R if r["loss"] is not None]
        disc = "-"
        if name != "base" and name not in _NOISE_SCALE and base:
            a = np.array([base[(r["seed"], r["iteration"])] for r in R])[te]
            b = S[te] > 0.5
            disc = f"{int((b & ~a).sum())} / {int((a & ~b).sum())}"
        full = "-" if name in _NOISE_SCALE else f"{np.mean(np.all(S > 0.5, axis=1)):.2f}"
        cells = [name, str(S.size), f"{S.mean():.3f}", f"{S[te].mean():.3f} ({int(te.sum())})", full,
                 f"{np.mean(held):.3f}" if held else "-", f"{np.median(losses):.3f}" if losses else "-", disc]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _range(text: str) -> list[int]:
    from gps_idg.study import parse_seeds

    return parse_seeds(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", default="peg_mdgps",
                    help="an experiment under experiments/ whose GPS stage trains a network (peg_mdgps, "
                         "peg_robust_idg)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a field of the experiment's config, as gps_idg.run --set (repeatable)")
    ap.add_argument("--seeds", default="0-9", help="seeds of the experiment (e.g. 0-9 or 0,3,5)")
    ap.add_argument("--iterations", default="6-11", help="GPS iterations whose S-step is refitted")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--jobs", type=int, default=2, help="seeds run in parallel processes")
    ap.add_argument("--out", default=None, help="write the per-triple rows here (JSON)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    variants = list(dict.fromkeys(["base"] + list(args.variants)))
    work = [(args.experiment, args.overrides, s, _range(args.iterations), variants) for s in _range(args.seeds)]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            rows = [r for part in pool.map(run_seed, work, chunksize=1) for r in part]
    else:
        rows = [r for w in work for r in run_seed(w)]
    base = [r for r in rows if r["variant"] == "base"]
    same = sum(r["success"] == r["loop_network"] for r in base)
    print(f"base fit reproduces the loop's network outcome on {same} of {len(base)} kept iterations")
    print(summary(rows))
    last = max((r["iteration"] for r in rows), default=0)
    members = [r["members"] for r in rows if r["variant"] == "ensemble5" and r["iteration"] == last]
    if members:
        full = np.all(np.array(members), axis=-1).sum(axis=0)  # [5] seeds at 4/4 per member
        print(f"ensemble5: each member alone ends 4/4 on {', '.join(map(str, full))} of the {len(members)} "
              f"seeds at iteration {last} (the same data, other minibatch orders)")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
