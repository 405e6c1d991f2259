"""Manipulation disturbances (grasp pull, hinge nudge), success from logs, eval wiring."""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from rdm_jax import envs, evaluation, results_io
from rdm_jax import records as records_lib
from rdm_jax.envs import manipulation as m
from rdm_jax.envs import manipulation_disturbance as md


@pytest.fixture(scope="module")
def box():
    return m.make_manipulation("close-box")


def _data(env, angle, gripper):
    qpos = m.initial_qpos(env.params, jnp.asarray(angle), jnp.asarray(gripper, jnp.float32))
    qvel = jnp.arange(1.0, 7.0, dtype=jnp.float32)
    return mjx.make_data(env.sys).replace(qpos=qpos.at[m.FINGERS].set(0.01), qvel=qvel)


def test_grasp_pull_moves_the_gripper_toward_its_start_and_opens(box):
    start = np.asarray(box.spec.gripper_start)
    grip = start + np.array([0.0, 0.06, -0.08])  # 10 cm from the start
    data = _data(box, 0.7, grip)
    out = md.disturb(box.params, data, jnp.asarray(True), jnp.asarray(False))
    moved = np.asarray(out.qpos[m.GRIPPER]) - grip
    np.testing.assert_allclose(np.linalg.norm(moved), md.GRASP_PULL, rtol=1e-5)
    np.testing.assert_allclose(moved / md.GRASP_PULL, [0.0, -0.6, 0.8], atol=1e-5)
    np.testing.assert_allclose(out.qpos[m.FINGERS], [m.MAX_FINGER] * 2)
    np.testing.assert_allclose(out.qvel[m.GRIPPER], 0.0)
    assert float(out.qpos[m.HINGE]) == pytest.approx(0.7)  # the hinge is not touched
    assert float(out.qvel[m.HINGE]) == 1.0
    # Near the start, the pull stops on it (never past it).
    near = md.disturb(box.params, _data(box, 0.7, start + 0.01), jnp.asarray(True), False)
    np.testing.assert_allclose(near.qpos[m.GRIPPER], start, atol=1e-6)


def test_nudge_turns_the_hinge_against_the_task_and_clips(box):
    out = md.disturb(box.params, _data(box, 0.1, [0, 0, 0.3]), jnp.asarray(False), True)
    assert float(out.qpos[m.HINGE]) == pytest.approx(0.1 + md.NUDGE_ANGLE)  # close-box: reopens
    assert float(out.qvel[m.HINGE]) == 0.0
    opener = m.make_manipulation("open-box")
    low = md.disturb(opener.params, _data(opener, 0.1, [0, 0, 0.3]), False, jnp.asarray(True))
    assert float(low.qpos[m.HINGE]) == 0.0  # open-box: 0.1 - 0.3 clipped at the range
    same = md.disturb(box.params, _data(box, 0.4, [0, 0, 0.3]), False, False)
    np.testing.assert_array_equal(same.qpos, _data(box, 0.4, [0, 0, 0.3]).qpos)


@pytest.mark.slow
def test_wrapper_fires_at_its_steps_whatever_the_key(box, monkeypatch):
    monkeypatch.setattr(md, "GRASP_STEP", 2)
    monkeypatch.setattr(md, "NUDGE_STEP", 3)
    wrapped = md.DisturbanceWrapper(box, "both")
    action = jnp.asarray([0.3, -0.2, -0.5, 1.0])

    @functools.partial(jax.jit, static_argnums=0)  # one compile per env, not op by op
    def episode(env, key):
        def body(state, _):
            state = env.step(state, action)
            return state, (state.obs, state.info.get("disturbed", jnp.zeros(())))

        return jax.lax.scan(body, env.reset(key), None, length=3)[1]

    def run(env, key):
        """(obs [3, obs_size], the 3 `disturbed` flags)."""
        obs, disturbed = episode(env, key)
        return np.asarray(obs), [float(d) for d in disturbed]

    key = jax.random.PRNGKey(3)
    (plain, _), (dist, fired) = run(box, key), run(wrapped, key)
    np.testing.assert_array_equal(plain[0], dist[0])  # step 1: nothing fired
    assert fired == [0.0, 1.0, 1.0]
    assert not np.allclose(plain[1], dist[1])  # step 2: the grasp pull
    assert float(dist[1][3]) == pytest.approx(2 * m.MAX_FINGER, abs=1e-6)  # fingers open
    assert float(dist[2][7]) > float(plain[2][7])  # step 3: the lid nudged open
    other, other_fired = run(wrapped, jax.random.PRNGKey(4))  # another start, same clock
    assert not np.allclose(other[0], dist[0]) and other_fired == fired


def test_wrapper_and_eval_env_reject_bad_input(box):
    with pytest.raises(ValueError, match="disturbance kind='shake'"):
        md.DisturbanceWrapper(box, "shake")
    with pytest.raises(ValueError, match="wraps a ManipulationEnv"):
        md.DisturbanceWrapper(envs.make("maze2d-umaze"), "both")
    with pytest.raises(ValueError, match="disturbance='nudge' exists for"):
        evaluation.make_eval_env("maze2d-umaze", disturbance="nudge")
    ev = evaluation.make_eval_env("close-box-demos", disturbance="grasp")
    assert isinstance(ev.env, md.DisturbanceWrapper) and ev.env.kind == "grasp"
    assert ev.episode_length == m.EPISODE_LENGTH and ev.env.observation_size == m.OBS_SIZE


def test_success_from_obs_reads_the_hinge_angle():
    obs = np.zeros((3, 4, m.OBS_SIZE))
    obs[0, :, 7] = [1.3, 1.0, 0.5, 0.1]  # close-box: reaches 0.15 at the end
    obs[1, :, 7] = [1.3, 0.1, 0.5, 0.6]  # passes, then reopened
    obs[2, :, 7] = [1.3, 1.2, 1.1, 0.16]  # never
    final, ever = m.success_from_obs("close-box", obs)
    np.testing.assert_array_equal(final, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(ever, [1.0, 1.0, 0.0])
    final, _ = m.success_from_obs("open-box", obs)  # open-box: θ >= 1.3
    np.testing.assert_array_equal(final, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"expected \[..., T, 12\]"):
        m.success_from_obs("close-box", obs[..., :5])
    with pytest.raises(ValueError, match="Unknown manipulation env 'hopper'"):
        m.success_from_obs("hopper", obs)


def test_table_shows_success_for_tasks_and_scores_otherwise():
    row = {}
    base = {"setting": "dd", "method": "dd", "n_seeds": 2, "n_episodes": 4}
    for name in records_lib.SUMMARY_METRICS:
        row[f"{name}_mean"], row[f"{name}_se"] = 10.0, 1.0
    task = {**base, **row, "success_mean": 0.75, "success_se": 0.05}
    table = results_io.format_table([task])
    assert "success" in table.splitlines()[0] and "0.75 ± 0.05" in table
    loco = {**base, **row, "success_mean": float("nan"), "success_se": float("nan")}
    assert "norm. score" in results_io.format_table([loco]).splitlines()[0]


def test_qpos_from_obs_inverts_the_observation(box):
    qpos = np.asarray([0.7, 0.01, -0.12, 0.25, 0.02, 0.02], np.float32)
    state = box.reset_to(qpos)
    np.testing.assert_allclose(m.qpos_from_obs(state.obs), qpos, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected \[..., 12\]"):
        m.qpos_from_obs(np.zeros(5))


def _fake_results(tmp_path, disturbance="both", t=6):
    """A results folder of one logged close-box episode (the lid closing linearly)."""
    import json

    from rdm_jax import rollout

    obs = np.zeros((1, t, m.OBS_SIZE), np.float32)
    obs[0, :, 0:3] = [0.0, -0.2, 0.3]
    obs[0, :, 3] = 0.07
    obs[0, :, 7] = np.linspace(1.2, 0.1, t)
    zeros = np.zeros((1, t), np.float32)
    log = rollout.EpisodeLog(
        obs=obs,
        action=np.zeros((1, t, m.ACTION_SIZE), np.float32),
        reward=zeros,
        done=zeros,
        alive=np.ones((1, t), bool),
        decision=np.zeros((1, t), np.int32),
        kl=np.linspace(0.01, 0.02, t)[None].astype(np.float32),
        distance=zeros,
        forwards=zeros,
        plan=np.zeros((1, t, 0, 0), np.float32),
        plan_index=np.zeros((1, t), np.int32),
    )
    res = tmp_path / "res"
    (res / "logs").mkdir(parents=True)
    results_io.save_log(str(res / "logs" / "rdm-x.npz"), log, np.array([[100, 0]]))
    meta = {"env_name": "close-box", "disturbance": disturbance, "settings": {"rdm-x": {}}}
    for name, value in (("meta", meta), ("summary", []), ("episodes", [])):
        (res / f"{name}.json").write_text(json.dumps(value))
    return res


@pytest.mark.requires_gl
def test_episode_video_renders_every_logged_step(tmp_path):
    import imageio.v3 as iio

    from experiments import video

    res = _fake_results(tmp_path)
    gif, kl = video.write_episode_media(str(res), "rdm-x", 0, str(tmp_path / "ep.gif"))
    frames = iio.imread(gif, index=None)
    assert frames.shape[1:] == (240, 320, 3) and 1 < frames.shape[0] <= 6
    assert not np.array_equal(frames[0], frames[-1])  # the lid moved
    assert os.path.getsize(kl) > 0
    assert video.disturbance_markers("both") == [
        (md.GRASP_STEP, "grasp pulled"),
        (md.NUDGE_STEP, "hinge nudged"),
    ]
    assert video.disturbance_markers("none") == []
    with pytest.raises(ValueError, match="episode=3 is outside the 1 logged"):
        video.write_episode_media(str(res), "rdm-x", 3)
