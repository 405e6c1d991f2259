"""Behavior policies (save / load / act, role selection, tiny PPO) and locomotion datasets
generated from saved policies (native MuJoCo), with their parity against the MJX env."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import behavior, integrity
from rdm_jax.data import cache, locomotion_data, transitions
from rdm_jax.envs import locomotion, toy

SPEC = behavior.PolicySpec("hopper", "gym", 11, 3, (16, 16))


def _random_params(seed: int, spec: behavior.PolicySpec = SPEC) -> behavior.PolicyParams:
    """Freshly initialised brax policy weights and a non-trivial normalizer."""
    nets = behavior.make_networks(spec)
    policy = nets.policy_network.init(jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=spec.observation_size).astype(np.float32)
    std = rng.uniform(0.5, 2.0, size=spec.observation_size).astype(np.float32)
    return behavior.PolicyParams(behavior.MeanStd(jnp.asarray(mean), jnp.asarray(std)), policy)


def _trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A policy directory like train_behavior.py writes, with random-init policies."""
    root = tmp_path_factory.mktemp("policies")
    env_dir = root / "hopper"
    env_dir.mkdir()
    checkpoints = []
    for i, ret in enumerate([5.0, 300.0, 900.0, 2700.0]):
        name = behavior.checkpoint_name(1000 * i)
        info = {"env_steps": 1000 * i, "eval_return": ret}
        behavior.save_policy(env_dir / name, SPEC, _random_params(i), info)
        checkpoints.append({**info, "file": name})
    roles = behavior.select_roles(checkpoints)
    with open(env_dir / behavior.CURVE_FILE, "w") as f:
        json.dump({"checkpoints": checkpoints, "roles": roles}, f)
    return str(root)


# ---------------------------------------------------------------- policy files


def test_spec_json_round_trip():
    assert behavior.PolicySpec.from_json(SPEC.to_json()) == SPEC


def test_save_load_round_trip(tmp_path):
    params = _random_params(0)
    path = tmp_path / "p.msgpack"
    behavior.save_policy(path, SPEC, params, {"env_steps": 7, "eval_return": 1.5})
    loaded = behavior.read_policy(path)
    assert loaded.spec == SPEC and loaded.info == {"env_steps": 7, "eval_return": 1.5}
    assert _trees_equal(loaded.params, params)
    assert os.path.getsize(path) < 10_000  # 16 x 16 MLP: ~600 floats
    # No temp file left; the checksum sidecar beside the policy.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.msgpack", "p.msgpack.sha256"]


def test_load_policy_modes(tmp_path):
    params = _random_params(1)
    path = tmp_path / "p.msgpack"
    behavior.save_policy(path, SPEC, params, {})
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(5, 11)), jnp.float32)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    det = behavior.load_policy(path, deterministic=True)
    sto = behavior.load_policy(path, deterministic=False)
    a = jax.jit(det)(obs, k1)
    assert a.shape == (5, 3) and bool(jnp.all(jnp.abs(a) <= 1.0))
    np.testing.assert_array_equal(a, jax.jit(det)(obs, k2))  # the key is ignored
    np.testing.assert_allclose(a, det(obs, k1), atol=1e-6)  # jit == no jit
    # Deterministic = tanh(loc); brax's tanh-Normal head outputs [loc, scale] per action and
    # the MLP sees (obs - mean) / std.
    nets = behavior.make_networks(SPEC)
    logits = nets.policy_network.apply(params.normalizer, params.policy, obs)  # [5, 6]
    np.testing.assert_allclose(a, jnp.tanh(logits[:, :3]), atol=1e-6)
    same = behavior.MeanStd(jnp.zeros(11), jnp.ones(11))
    pre = behavior.PolicyParams(same, params.policy)
    shifted = (obs - params.normalizer.mean) / params.normalizer.std
    np.testing.assert_allclose(a, behavior.policy_apply(SPEC, pre, shifted, k1, True), atol=1e-5)
    s1, s1b, s2 = jax.jit(sto)(obs, k1), jax.jit(sto)(obs, k1), jax.jit(sto)(obs, k2)
    np.testing.assert_array_equal(s1, s1b)
    assert not np.allclose(s1, s2) and not np.allclose(s1, a)
    # One unbatched obs, default mode (deterministic): row 0 of the batched actions.
    np.testing.assert_allclose(behavior.load_policy(path)(obs[0], k1), a[0], atol=1e-6)


def test_policy_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        behavior.read_policy(tmp_path / "missing.msgpack")
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(integrity.UnverifiedError, match=f"{bad} has no bad.msgpack.sha256"):
        behavior.read_policy(bad)  # no sums file: refused before its bytes are read
    with pytest.raises(ValueError, match="policy file"):
        behavior.read_policy(bad, allow_unverified=True)
    with pytest.raises(FileNotFoundError, match=r"train_behavior\.py"):
        behavior.read_curve(tmp_path)
    with pytest.raises(ValueError, match="Unknown PPO preset"):
        behavior.preset("huge")
    with pytest.raises(ValueError, match="Unknown PPOConfig fields"):
        behavior.preset("tiny", num_env=3)


def test_select_roles_hand_made():
    curve = [
        {"env_steps": 0, "eval_return": 10.0, "file": "a"},
        {"env_steps": 1, "eval_return": 800.0, "file": "b"},
        {"env_steps": 2, "eval_return": 1150.0, "file": "c"},
        {"env_steps": 3, "eval_return": 3300.0, "file": "d"},
        {"env_steps": 4, "eval_return": float("nan"), "file": "e"},
        {"env_steps": 5, "eval_return": 3000.0, "file": "f"},
    ]
    # Expert: the best return (d, 3300). Medium: closest to 3300 / 3 = 1100 -> c (|1150 -
    # 1100| = 50 < |800 - 1100| = 300). Replay: everything up to c.
    roles = behavior.select_roles(curve)
    assert roles == {"expert": "d", "medium": "c", "replay": ["a", "b", "c"]}
    assert behavior.select_roles(curve, medium_fraction=0.25)["medium"] == "b"  # 825
    with pytest.raises(ValueError, match="finite"):
        behavior.select_roles([{"env_steps": 0, "eval_return": float("nan"), "file": "x"}])


@pytest.mark.slow
def test_tiny_ppo_writes_checkpoints_and_curve(tmp_path):
    """brax PPO plumbing (callbacks, files, roles) on the physics-free toy env; brax PPO on
    the MJX hopper itself is tests/test_brax_ppo.py's job."""
    cfg = behavior.preset("tiny")
    logs = []
    curve = behavior.train_ppo(cfg, tmp_path, log=logs.append, env=toy.PointEnv(dim=3))
    steps = [c["env_steps"] for c in curve["checkpoints"]]
    assert steps[0] == 0 and steps == sorted(steps) and len(steps) == cfg.num_evals
    assert steps[-1] >= cfg.num_timesteps and len(logs) == cfg.num_evals
    assert all(np.isfinite(c["eval_return"]) for c in curve["checkpoints"])
    assert behavior.read_curve(tmp_path)["roles"] == curve["roles"]
    assert curve["roles"]["expert"] in {c["file"] for c in curve["checkpoints"]}
    loaded = behavior.read_policy(tmp_path / curve["roles"]["expert"])
    assert loaded.spec == behavior.PolicySpec("hopper", "gym", 3, 3, (8,))
    act = behavior.load_policy(tmp_path / curve["roles"]["medium"], deterministic=False)
    assert act(jnp.zeros(3), jax.random.PRNGKey(0)).shape == (3,)


# ---------------------------------------------------------------- locomotion datasets


def test_native_env_healthy_rules():
    walker = locomotion_data.NativeLocomotion("walker2d")
    qpos0, qvel0 = walker.model.qpos0.copy(), np.zeros(walker.model.nv)
    for z, angle, healthy in [(1.25, 0.0, True), (0.75, 0.0, False), (2.1, 0.0, False)]:
        qpos = qpos0.copy()
        qpos[1], qpos[2] = z, angle
        walker.reset(qpos, qvel0)
        assert walker.healthy() == healthy, (z, angle)
    hopper = locomotion_data.NativeLocomotion("hopper")
    qpos = hopper.model.qpos0.copy()
    hopper.reset(qpos, np.zeros(hopper.model.nv))
    assert hopper.healthy()
    qvel = np.zeros(hopper.model.nv)
    qvel[3] = 150.0  # |state[1:]| < 100 is violated
    hopper.reset(qpos, qvel)
    assert not hopper.healthy()


@pytest.mark.slow
def test_native_env_matches_mjx_env():
    """Same start, same actions: obs, reward and done agree with envs.locomotion (fast
    physics keeps the MJX compile short; the physics options live in mj_model either way)."""
    env = locomotion.make_locomotion("hopper", physics="fast")
    native = locomotion_data.NativeLocomotion("hopper", physics="fast")
    actions = jax.random.uniform(jax.random.PRNGKey(3), (40, 3), minval=-1, maxval=1)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))

    def body(s, a):
        s = env.step(s, a)
        return s, (s.obs, s.reward, s.done)

    _, (obs, rew, done) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    got = native.reset(np.asarray(state.pipeline_state.qpos), np.asarray(state.pipeline_state.qvel))
    np.testing.assert_allclose(got, state.obs, atol=1e-6)
    n_alive = int(np.argmax(np.asarray(done) > 0)) + 1 if np.any(done) else 40
    for t in range(n_alive):
        o, r, d = native.step(np.asarray(actions[t], np.float64))
        np.testing.assert_allclose(o, obs[t], atol=2e-3, err_msg=f"step {t}")
        assert abs(r - float(rew[t])) < 0.05 and d == bool(done[t]), t


def _gen(name, n, policy_dir, **kw):
    return locomotion_data.generate_locomotion_dataset(name, n, policy_dir=policy_dir, **kw)


def test_generation_from_saved_policies(policy_dir):
    data = _gen("hopper-medium", 300, policy_dir, num_envs=4)
    assert data.observations.shape == (300, 11) and data.actions.shape == (300, 3)
    assert np.all(np.abs(data.actions) <= 1.0)
    bounds = transitions.episode_bounds(data.terminals, data.timeouts)
    assert len(bounds) >= 2 and data.terminals.any()  # random-init hoppers fall
    assert not np.any(data.terminals & data.timeouts) and (data.terminals | data.timeouts)[-1]
    # Within an episode next_observations[t] == observations[t + 1].
    same = np.ones(300, bool)
    same[bounds[:, 1] - 1] = False
    np.testing.assert_array_equal(data.next_observations[same], data.observations[1:][same[:-1]])
    assert data.metadata["env"] == "hopper" and "step_0000002000" in data.metadata["policy"]
    # Same seed: identical; num_envs does not change the data.
    for other in (
        _gen("hopper-medium", 300, policy_dir, num_envs=4),
        _gen("hopper-medium", 300, policy_dir, num_envs=3),
    ):
        np.testing.assert_array_equal(other.observations, data.observations)
        np.testing.assert_array_equal(other.timeouts, data.timeouts)
    assert not np.array_equal(
        _gen("hopper-medium", 300, policy_dir, seed=1).observations, data.observations
    )


def test_medium_expert_is_medium_then_expert(policy_dir):
    me = _gen("hopper-medium-expert", 400, policy_dir, num_envs=4)
    medium = _gen("hopper-medium", 200, policy_dir, num_envs=4)
    expert = _gen("hopper-expert", 200, policy_dir, num_envs=4)
    for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(
            getattr(me, key), np.concatenate([getattr(medium, key), getattr(expert, key)])
        )
    replay = _gen("hopper-medium-replay", 300, policy_dir, num_envs=4)
    assert replay.num_transitions == 300
    # Returns 5, 300, 900, 2700: expert = step 3000, medium = step 2000 (900 = 2700 / 3).
    for f in ("step_0000000000", "step_0000001000", "step_0000002000"):
        assert f in replay.metadata["policy"]
    assert "step_0000003000" not in replay.metadata["policy"]


def test_cache_key_follows_policy_files(policy_dir, tmp_path):
    path = lambda: cache.dataset_path(
        "hopper-expert", 100, cache_dir=tmp_path, policy_dir=policy_dir
    )
    before = path()
    expert = os.path.join(policy_dir, "hopper", behavior.checkpoint_name(3000))
    with open(expert, "rb") as f:
        original = f.read()
    try:
        behavior.save_policy(expert, SPEC, _random_params(9), {"eval_return": 2700.0})
        assert path() != before
    finally:
        with open(expert, "wb") as f:
            f.write(original)
    assert path() == before
    with pytest.raises(ValueError, match="Unknown locomotion dataset"):
        locomotion_data.split_name("hopper-random")
