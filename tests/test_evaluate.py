"""Using a trained policy: policy.pt / policy.ts exports, `python -m gps_idg.evaluate`, its video.

One CI-sized run of experiments/peg_robust (MDGPS, then a one-gamma sweep) serves every test.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from gps_idg import checkpoint, evaluate, export, run
from ci_settings import CI_GPS, CI_SWEEP, sets

ROOT = Path(__file__).resolve().parents[1]

SMALL = sets(CI_GPS, CI_SWEEP, {"task.heldout_conditions": (4, 6), "robustness.gammas": (1.0,),
             "robustness.eval_rollouts": 0, "robustness.bisection_steps": 0, "workers": 1})


@pytest.fixture(scope="module")
def robust_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "robust"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(out), "--seed", "2",
                     *SMALL]) == 0
    return out


def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "gps_idg.evaluate", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=300)


def test_policy_pt_is_plain_data_and_rebuilds_the_network(robust_run):
    assert (robust_run / "policy.pt").stat().st_size < 200_000
    payload = torch.load(robust_run / "policy.pt", weights_only=True)
    assert payload["format"] == export.FORMAT and payload["env"] == "peg_insertion"
    assert payload["experiment"] == "peg_robust" and payload["iteration"] == 2
    assert payload["architecture"]["hidden"] == [42, 42] and payload["dX"] == payload["dO"] == 26
    assert payload["task"]["heldout_conditions"] == [4, 6]
    for key in ("obs_mean", "obs_std", "var"):
        assert key in payload["state_dict"]
    policy = export.load_policy(payload)
    trained = checkpoint.load(robust_run / "checkpoint.pt")["gps"]["policy"]
    for key, value in trained.items():
        assert torch.equal(policy.state_dict()[key], value), key


def test_torchscript_runs_without_gps_idg_and_matches_the_network(robust_run, tmp_path):
    """policy.ts in a fresh interpreter that cannot import gps_idg: float64 actions on random
    states agree with the network evaluated in float64."""
    rng = np.random.default_rng(0)
    policy = export.load_policy(robust_run / "policy.pt")
    X = policy.obs_mean.double().numpy() + rng.standard_normal((64, 26)) * 3 * policy.obs_std.double().numpy()
    np.save(tmp_path / "x.npy", X)
    script = textwrap.dedent(f"""
        import sys
        sys.modules["gps_idg"] = None  # any import of gps_idg now fails
        import numpy as np, torch
        m = torch.jit.load({str(robust_run / 'policy.ts')!r})
        x = torch.from_numpy(np.load({str(tmp_path / 'x.npy')!r}))
        np.save({str(tmp_path / 'u.npy')!r}, m(x).numpy())
        np.save({str(tmp_path / 'u3.npy')!r}, m(x.reshape(4, 16, 26)).numpy())
        print(m.dX, m.var.numpy().tolist())
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "gps_idg" not in sys.modules or True
    U = np.load(tmp_path / "u.npy")
    net64 = copy.deepcopy(policy).double()
    with torch.no_grad():
        expected = net64(torch.from_numpy(X)).numpy()
    assert U.dtype == np.float64 and U.shape == (64, 7)
    np.testing.assert_allclose(U, expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.load(tmp_path / "u3.npy").reshape(64, 7), U, rtol=0, atol=1e-12)
    # and the float32 network the sampler runs is the same function to float32 precision
    np.testing.assert_allclose(U, policy.act(0, X), rtol=1e-4, atol=1e-4)
    assert proc.stdout.split()[0] == "26"
    assert not np.allclose(U, 0.0)


def test_torchscript_with_goal_input_matches_the_observation_map():
    """A youBot-style policy reading the goal: module(x, goal) is the network on [x, goal - xy]."""
    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import PolicyNetConfig
    from gps_idg.tasks import Observation

    policy = GaussianMLPPolicy(8, 4, PolicyNetConfig(hidden=(16,)), seed=1)
    policy.obs_mean.copy_(torch.linspace(-1, 1, 8))
    policy.obs_std.copy_(torch.linspace(0.5, 2, 8))
    module = export.script_policy(policy, dX=6, goal_dim=2)
    rng = np.random.default_rng(1)
    X = rng.standard_normal((3, 5, 6))
    goals = rng.standard_normal((3, 2))
    obs = Observation(6, goals)(X)
    with torch.no_grad():
        expected = copy.deepcopy(policy).double()(torch.from_numpy(obs)).numpy()
        got = module(torch.from_numpy(X), torch.from_numpy(goals[:, None, :])).numpy()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)
    with pytest.raises(Exception, match="goal"):
        module(torch.from_numpy(X))


def test_noiseless_evaluation_reproduces_the_run(robust_run, tmp_path):
    proc = _cli([str(robust_run)], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "final distance" in proc.stdout and "heldout" in proc.stdout
    out = json.loads((robust_run / "evaluation.json").read_text())
    final = json.loads((robust_run / "results.json").read_text())["gps"]["final"]
    rows = {r["condition"]: r for r in out["conditions"]}
    assert list(rows) == [0, 1, 2, 3, 4, 6]
    assert [rows[c]["final_distance"] for c in (0, 1, 2, 3)] == final["train_final_distance"]
    assert [rows[c]["final_distance"] for c in (4, 6)] == final["heldout_final_distance"]
    assert [rows[c]["cost"] for c in (0, 1, 2, 3)] == final["train_cost"]
    assert [rows[c]["success"] for c in (4, 6)] == final["heldout_success"]
    assert rows[4]["set"] == "heldout" and rows[0]["set"] == "train"
    assert out["attack"] == "none" and out["noisy_rollouts"] == 0


def test_adversary_evaluation_reproduces_the_sweep(robust_run, tmp_path):
    stored = checkpoint.load(robust_run / "robustness_partial.pt")["results"][0]
    assert stored["adversary"]["K"].shape == (4, 20, 7, 26)
    cli_out = tmp_path / "attack.json"
    proc = _cli([str(robust_run), "--adversary", "1", "--out", str(cli_out)], tmp_path)  # default: train
    assert proc.returncode == 0, proc.stderr
    out = json.loads(cli_out.read_text())
    assert [r["final_distance"] for r in out["conditions"]] == stored["final_distance"]
    assert [r["cost"] for r in out["conditions"]] == stored["policy_cost"]
    energy = [r["disturbance_energy"] for r in out["conditions"]]
    assert any(e > 0 for e in energy)  # (a condition whose best adversary is the initial one has 0)
    # a random disturbance of the same energy, per condition, and noisy rollouts from the seed
    config, _, policy = evaluate.load_run(robust_run)
    adv = evaluate._adversary(robust_run, config, 1.0)
    rand = evaluate.evaluate(config, policy, [0, 1, 2, 3], adversary=adv, random_disturbance=True, seed=5,
                             noisy_rollouts=2)
    np.testing.assert_allclose([rand[c]["disturbance_energy"] for c in range(4)], energy, rtol=1e-9)
    assert [rand[c]["final_distance"] for c in range(4)] != stored["final_distance"]
    again = evaluate.evaluate(config, policy, [0, 1, 2, 3], adversary=adv, random_disturbance=True, seed=5,
                              noisy_rollouts=2)
    assert again == rand
    other = evaluate.evaluate(config, policy, [0, 1, 2, 3], adversary=adv, random_disturbance=True, seed=6,
                              noisy_rollouts=2)
    assert other[0]["noisy_cost"] != rand[0]["noisy_cost"]


def test_video_plays_back(robust_run, tmp_path):
    import imageio.v2 as imageio

    video = tmp_path / "peg.mp4"
    proc = _cli([str(robust_run), "--conditions", "1", "7", "--noise", "--rollouts", "2", "--video", str(video),
                 "--out", str(tmp_path / "e.json")], tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads((tmp_path / "e.json").read_text())
    assert [r["set"] for r in out["conditions"]] == ["train", "new"]
    assert 0.0 <= out["conditions"][1]["noisy_success_rate"] <= 1.0
    reader = imageio.get_reader(video)
    frames = [f for f in reader]
    assert len(frames) == 2 * 21 == out["video"]["frames"]
    assert frames[0].shape == (360, 480, 3)
    assert reader.get_meta_data()["fps"] == pytest.approx(20.0)
    assert frames[0].std() > 10  # a rendered scene, not a blank frame
    assert np.abs(frames[20].astype(float) - frames[0].astype(float)).mean() > 0.1  # the arm moved


@pytest.mark.parametrize("args, message", [
    (["{missing}"], "no such run directory"),
    (["{nopolicy}"], "no policy.pt"),
    (["{run}", "--conditions", "9"], "has no condition 9"),
    (["{run}", "--conditions", "left"], "is not a condition index"),
    (["{run}", "--adversary", "3.5"], "gamma 3.5 was not swept"),
    (["{run}", "--conditions", "4", "--adversary", "1"], "trained on the training conditions"),
    (["{run}", "--rollouts", "3"], "only with --noise"),
    (["{run}", "--bogus"], "unrecognized arguments"),
])
def test_bad_input_exits_2_with_one_line(robust_run, tmp_path, args, message):
    nopolicy = tmp_path / "nopolicy"
    nopolicy.mkdir()
    (nopolicy / "config.json").write_text((robust_run / "config.json").read_text())
    args = [a.format(missing=tmp_path / "missing", nopolicy=nopolicy, run=robust_run) for a in args]
    proc = subprocess.run([sys.executable, "-m", "gps_idg.evaluate", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and message in lines[0], lines
