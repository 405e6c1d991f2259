"""The checkpoints and behavior policies shipped inside the package load and fit their envs."""

import dataclasses
import functools
import os
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rdm_jax
from rdm_jax import behavior, envs
from rdm_jax import checkpoint as ckpt
from rdm_jax import denoiser as denoiser_lib
from rdm_jax import model as model_lib

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

_ROOT = os.path.dirname(rdm_jax.__file__)
_CHECKPOINTS = sorted(os.listdir(os.path.join(_ROOT, "checkpoints")))
_POLICY_ENVS = sorted(
    d for d in os.listdir(os.path.join(_ROOT, "policies")) if not d.endswith(".md")
)


def test_something_is_shipped():
    assert {"maze2d-umaze", "hopper-medium-expert"} <= set(_CHECKPOINTS)
    assert {"hopper", "walker2d"} <= set(_POLICY_ENVS)


@pytest.mark.parametrize("name", _CHECKPOINTS)
def test_shipped_planner_loads_and_denoises(name):
    loaded = ckpt.load_checkpoint(os.path.join(_ROOT, "checkpoints", name))
    mc = loaded.config
    assert loaded.meta["kind"] == "planner" and loaded.meta["param_dtype"] == "float16"
    env = envs.make(mc.env_name)
    model_lib.check_env_dims(mc, env.observation_size, env.action_size)  # raises on mismatch
    assert set(loaded.normalizers) >= {"observations"}
    # Every weight was cast back to float32 and is finite.
    assert all(
        x.dtype == np.float32 and np.isfinite(x).all() for x in jax.tree.leaves(loaded.params)
    )
    # One denoiser call on a noisy batch gives a finite x0 estimate of the right shape.
    planner = model_lib.build_model(mc)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, mc.horizon, mc.transition_dim))
    t = jnp.full((2,), mc.n_diffusion_steps // 2, jnp.int32)
    cond = jnp.ones((2, 1)) if mc.condition == "returns" else None
    # Jitted: one compile of the network instead of one per op (~2.5 vs ~7 s for a maze net).
    model_x0 = jax.jit(functools.partial(denoiser_lib.model_x0, planner.diffusion))
    x0 = model_x0(loaded.params.denoiser, x, t, cond)
    assert x0.shape == x.shape and np.isfinite(np.asarray(x0)).all()


@pytest.mark.parametrize("env_name", _POLICY_ENVS)
def test_shipped_policies_have_roles_and_act(env_name):
    policy_dir = os.path.join(_ROOT, "policies", env_name)
    curve = behavior.read_curve(policy_dir)
    roles = curve["roles"]
    by_file = {c["file"]: c for c in curve["checkpoints"]}
    expert, medium = by_file[roles["expert"]], by_file[roles["medium"]]
    assert expert["eval_return"] == max(c["eval_return"] for c in curve["checkpoints"])
    # D4RL's recipe: medium at about a third of the expert's return, trained before it.
    assert 0.2 < medium["eval_return"] / expert["eval_return"] < 0.5
    assert medium["env_steps"] < expert["env_steps"]
    assert roles["replay"][-1] == roles["medium"]
    env = envs.make(env_name)
    act = behavior.load_policy(os.path.join(policy_dir, roles["expert"]))
    a = act(jnp.zeros((env.observation_size,)), jax.random.PRNGKey(0))
    assert a.shape == (env.action_size,) and np.all(np.abs(np.asarray(a)) <= 1.0)


_LOCOMOTION = [n for n in _CHECKPOINTS if n.startswith(("hopper-", "walker2d-"))]


@pytest.mark.slow
@pytest.mark.parametrize("name", _LOCOMOTION)
def test_shipped_locomotion_planner_stays_upright(name):
    # A shipped locomotion planner hops / walks. On one fixed seed of the
    # deterministic (ε = 0) MJX gym-physics env, planning from scratch every 8 steps, the
    # body must stay healthy (no termination) for 100 steps and move forward. A planner that
    # falls (an earlier U-Net hopper fell within 16-216 steps) fails this.
    from rdm_jax import evaluation
    from rdm_jax import replan as rp

    loaded = ckpt.load_checkpoint(os.path.join(_ROOT, "checkpoints", name))
    mc = loaded.config
    n = mc.n_diffusion_steps
    setting = rp.ReplanConfig(
        method="diffuser",
        n_scratch=n,
        n_future=max(1, n // 5),
        n_past=max(1, n // 5),
        kl_steps=(max(2, n // 10),),
        scratch_interval=8,
    )
    eval_env = evaluation.make_eval_env(mc.env_name, epsilon=0.0, episode_length=100)
    result = evaluation.evaluate(loaded, [setting], eval_env, seeds=[0], episodes_per_seed=1)
    (rec,) = result.records
    assert rec["length"] == 100, rec  # never terminated: stayed upright for 100 steps
    assert rec["finite"], rec
    # Healthy reward is 1 per step; forward motion adds to it. The walker2d-medium-replay
    # planner learned from data that averages 3.6 normalized (mostly early policies that
    # fall): it walks, slowly (100-step returns 105-120 on seeds 0-3), so its bar is
    # standing still's return plus net forward progress.
    min_return = 100.0 if name == "walker2d-medium-replay" else 150.0
    assert rec["return"] > min_return, rec


def test_eval_precision_is_a_run_time_choice_with_the_same_weights():
    # --config.eval.matmul_dtype swaps the conv precision of a loaded checkpoint, not its
    # weights; "" keeps the checkpoint's (float32 for every shipped one).
    from experiments import from_config
    from experiments.configs import maze2d

    path = os.path.join(_ROOT, "checkpoints", "maze2d-umaze")
    cfg = maze2d.get_config()
    cfg.env_name = "maze2d-umaze"
    kept, _ = from_config.load_for_eval(cfg, path)
    cfg.eval.matmul_dtype = "bfloat16"
    mixed, _ = from_config.load_for_eval(cfg, path)
    assert (kept.config.matmul_dtype, mixed.config.matmul_dtype) == ("float32", "bfloat16")
    assert kept.config == dataclasses.replace(mixed.config, matmul_dtype="float32")
    jax.tree.map(np.testing.assert_array_equal, kept.params, mixed.params)
    cfg.eval.matmul_dtype = "float16"
    with pytest.raises(ValueError, match="matmul_dtype 'float16'; expected one of"):
        from_config.load_for_eval(cfg, path)


def test_planners_in_git_history_name_their_restore_command(tmp_path):
    """A planner kept in git history: not in the tree, held by its commit, and a load of
    its missing folder says how to restore it."""
    root = os.path.dirname(_ROOT)
    for name, sha in ckpt.IN_GIT_HISTORY.items():
        assert name not in _CHECKPOINTS, name
        tree = subprocess.run(
            ["git", "-C", root, "ls-tree", "--name-only", sha, f"rdm_jax/checkpoints/{name}/"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        assert tree, (name, sha)  # the commit's tree holds the planner's step folder
    missing = tmp_path / "rdm_jax" / "checkpoints" / "maze2d-medium"
    with pytest.raises(FileNotFoundError, match=r"git checkout 78cd070 -- rdm_jax/checkpoints/"):
        ckpt.load_checkpoint(str(missing))
    with pytest.raises(FileNotFoundError, match="the path does not exist"):
        ckpt.load_checkpoint(str(tmp_path / "not-a-planner"))


def test_planners_without_kept_weights_name_their_results_and_recipe(tmp_path):
    """A planner whose weights are not kept: not in the tree or in IN_GIT_HISTORY, its
    results folder exists, and a load of its folder names that folder and the commands
    that train one of its recipe at the evaluated step."""
    root = os.path.dirname(_ROOT)
    for name, (dataset, step) in ckpt.NOT_KEPT.items():
        assert name not in _CHECKPOINTS and name not in ckpt.IN_GIT_HISTORY, name
        assert os.path.isdir(os.path.join(root, "results", name)), name
        cmd = ckpt.retrain_commands(name)
        assert f"--dataset={dataset} " in cmd and f"--config.train.num_steps={step} " in cmd
        assert "--config.data.use_padding=False" in cmd and f"checkpoints/{name}'" in cmd
    missing = tmp_path / "rdm_jax" / "checkpoints" / "walker2d-medium-nopad"
    with pytest.raises(FileNotFoundError, match=r"results/walker2d-medium-nopad/.*make_dataset"):
        ckpt.load_checkpoint(str(missing))
    with pytest.raises(KeyError, match="expected one of"):
        ckpt.retrain_commands("maze2d-medium")
