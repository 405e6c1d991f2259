"""scripts/intervention_episode.py on the shipped hopper planner: a 30-step pushed episode.

One run (fast physics, no calibration: one compile; marked slow) checks the files, the
recorded push and, against a replay of the same env key and actions without the push, that
the state changed by the payload at the push step and not before. Bad options are refused
before anything loads (fast). The library pieces: test_intervention.py.
"""

import dataclasses
import importlib.util
import json
import os
import re
import sys

import mujoco
import numpy as np
import pytest

from experiments.configs import locomotion as locomotion_config
from rdm_jax import envs
from rdm_jax.analysis import intervention, intervention_files, pushed_episode
from rdm_jax.envs import locomotion

_ROOT = os.path.join(os.path.dirname(__file__), "..")
_SPEC = importlib.util.spec_from_file_location(
    "intervention_episode", os.path.join(_ROOT, "scripts", "intervention_episode.py")
)
ie = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = ie  # dataclasses look their module up by name
_SPEC.loader.exec_module(ie)

T, PUSH_STEP, PUSH, SEED = 30, 10, -2.0, 100
TOL = 1e-4  # native float64 replay vs MJX float32 over 10 steps (measured 1.2e-6)


def _config():
    config = locomotion_config.get_config()
    config.env_kwargs.physics = "fast"  # Euler: compiles in about half the time of RK4
    return config


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("intervention"))
    opts = intervention.EpisodeOptions(
        out=out,
        episode_length=T,
        push_step=PUSH_STEP,
        push=(PUSH,),
        seed=SEED,
        calibrate=False,  # thresholds of config.replan: one compile instead of two
        video_every=3,
    )
    result, log = ie.run_intervention(_config(), opts, argv=["intervention_episode.py"])
    return out, result, log


@pytest.mark.slow  # compiles a planner and an MJX env; out of the fast lane
@pytest.mark.requires_gl  # the run writes episode.gif
def test_files_and_recorded_push(run):
    out, result, _ = run
    with open(os.path.join(out, "episode.json")) as f:
        saved = json.load(f)
    assert saved["push"] == json.loads(json.dumps(result["push"]))
    push = saved["push"]
    assert push["step"] == PUSH_STEP and push["observed_at"] == PUSH_STEP
    assert push["payload"] == [PUSH, 0.0, 0.0, 0.0, 0.0, 0.0]  # hopper nv = 6
    assert push["fired"] and push["seen_by_planner"]
    steps = saved["per_step"]
    assert all(len(v) == T for v in steps.values())
    assert set(steps["decision"]) <= {"keep", "future", "scratch", "past"}
    assert steps["decision"][0] == "scratch"  # the first plan
    assert saved["totals"]["length"] == sum(steps["alive"])
    assert saved["totals"]["return"] == pytest.approx(sum(steps["reward"]), rel=1e-5)
    assert saved["totals"]["diffusion_steps"] == sum(steps["forwards"])
    # RDM's rule and the probe score the same plan with the same keys wherever both ran.
    kl, probe = np.array(steps["kl"], float), np.array(steps["kl_probe"], float)
    both = np.isfinite(kl) & np.isfinite(probe)
    assert both.sum() > T // 2
    np.testing.assert_allclose(kl[both], probe[both], rtol=1e-4)
    # Counts around the push cover [push − window, push) and [push, push + window).
    around = saved["around_push"]
    assert around["before"]["steps"] == PUSH_STEP and around["after"]["steps"] == T - PUSH_STEP
    # Paths inside the repository are recorded repository-relative (tmp_path is outside).
    assert (
        saved["checkpoint"]
        == saved["flags"]["checkpoint"]
        == ie.provenance.repo_path(intervention.DEFAULT_CHECKPOINT)
    )
    assert saved["checkpoint"] == os.path.join("rdm_jax", "checkpoints", "hopper-medium-expert")
    assert sorted(saved["files"]) == sorted(intervention_files.FILES)
    assert os.path.getsize(os.path.join(out, "kl_curve.png")) > 0
    assert 0 < os.path.getsize(os.path.join(out, "episode.gif")) < 2_000_000


@pytest.mark.slow
@pytest.mark.requires_gl
def test_state_jumps_by_the_payload_at_the_push_step(run):
    _, _, log = run
    # Replay the episode's actions without the push in native MuJoCo (same model and
    # options as the MJX env; no compile), from the logged start state. Root x is not
    # observed, and the dynamics do not depend on it: x = 0.
    env = envs.make("hopper", physics="fast")
    mj = env.mj_model
    data = mujoco.MjData(mj)
    data.qpos[:] = np.concatenate([[0.0], log.obs[0, : mj.nq - 1]])
    data.qvel[:] = log.obs[0, mj.nq - 1 :]
    mujoco.mj_forward(mj, data)
    low, high = mj.actuator_ctrlrange.T
    replay = [log.obs[0]]
    for t in range(PUSH_STEP):
        data.ctrl[:] = np.clip(log.action[t], low, high)
        for _ in range(locomotion.FRAME_SKIP):
            mujoco.mj_step(mj, data)
        replay.append(np.concatenate([data.qpos[1:], np.clip(data.qvel, -10, 10)]))
    replay = np.stack(replay)  # [PUSH_STEP + 1, obs_dim]
    # Equal (to float32 vs float64 physics) before the push; at it, only the root forward
    # velocity (obs 5 = qvel[0]) differs, by the payload.
    np.testing.assert_allclose(log.obs[:PUSH_STEP], replay[:PUSH_STEP], atol=TOL)
    diff = log.obs[PUSH_STEP] - replay[PUSH_STEP]
    assert diff[5] == pytest.approx(PUSH, abs=TOL)
    np.testing.assert_allclose(np.delete(diff, 5), 0.0, atol=TOL)


@pytest.mark.parametrize(
    "kwargs, bad",
    [
        (dict(push_step=T, episode_length=T), f"push_step={T}"),
        (dict(push_step=-1), "push_step=-1"),
        (dict(push_step=0), "push_step=0"),
        (dict(push=(float("nan"),)), "push=[nan]"),
        (dict(method="mpc"), "method='mpc'"),
        (dict(calibration_episodes=0), "calibration_episodes=0"),
    ],
)
def test_bad_options_raise_naming_the_value(kwargs, bad):
    opts = intervention.EpisodeOptions(**{"episode_length": T, "push_step": PUSH_STEP, **kwargs})
    with pytest.raises(ValueError, match=re.escape(bad)):
        ie.run_intervention(_config(), opts)


def test_a_planner_of_another_domain_is_refused_before_anything_loads(tmp_path):
    maze = os.path.join(_ROOT, "rdm_jax", "checkpoints", "maze2d-umaze")
    opts = intervention.EpisodeOptions(checkpoint=maze, episode_length=T, push_step=PUSH_STEP)
    with pytest.raises(ValueError, match="plans for 'maze2d-umaze'; expected a locomotion"):
        pushed_episode.output_folder(opts)
    # A folder holding an earlier run is refused without `overwrite`, and named.
    (tmp_path / "episode.json").write_text("{}")
    opts = intervention.EpisodeOptions(out=str(tmp_path), episode_length=T, push_step=PUSH_STEP)
    with pytest.raises(FileExistsError, match="already holds results"):
        pushed_episode.output_folder(opts)
    env_name, out = pushed_episode.output_folder(dataclasses.replace(opts, overwrite=True))
    assert (env_name, out) == ("hopper", str(tmp_path))
