"""Training converges on a toy dataset; checkpoints round-trip and resume exactly."""

import dataclasses
import functools
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import networks, sampling, summaries, training
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import SequenceConfig, make_sequence_dataset, sample_batch

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

HORIZON = toys.TINY_HORIZON
# One small train config shared by the resume/seed/checkpoint tests, so they share one
# compiled train step (through the persistent compilation cache).
TC_SMALL = training.TrainConfig(batch_size=8, num_steps=6, ema_start=2, ema_decay=0.5)


tiny_model = toys.tiny_model


@functools.cache
def _small_step(mc):
    """`make_train_step(build_model(mc), TC_SMALL)`, built once per model config: the tests
    below share one traced and compiled step instead of tracing their own."""
    return training.make_train_step(model_lib.build_model(mc), TC_SMALL)


@pytest.fixture(scope="module")
def dataset():
    data = toys.line_dataset(n_episodes=16, length=24)
    return make_sequence_dataset(
        data, SequenceConfig(horizon=HORIZON, max_path_length=24, normalizer="limits")
    )


@pytest.fixture(scope="module")
def trained(dataset):
    mc = tiny_model()
    tc = training.TrainConfig(
        learning_rate=2e-3, batch_size=32, num_steps=300, ema_decay=0.9, ema_start=50
    )
    planner = model_lib.build_model(mc)
    step = training.make_train_step(planner, tc)
    state = training.init_train_state(mc, tc)
    state, history = training.run_training(step, state, dataset, tc.num_steps, log_every=25)
    return mc, tc, planner, state, history


def test_training_lowers_loss_clearly(trained):
    *_, history = trained
    first, last = history[0]["diffusion_loss"], np.mean([h["diffusion_loss"] for h in history[-3:]])
    assert last < 0.6 * first, (first, last)
    inv_first, inv_last = history[0]["inv_loss"], history[-1]["inv_loss"]
    assert inv_last < 0.65 * inv_first, (inv_first, inv_last)
    assert all(np.isfinite(h["loss"]) for h in history)


def test_samples_are_closer_to_data_than_noise(trained, dataset):
    # Data windows are straight lines: their second differences are exactly 0 (up to the
    # affine normalizer). Gaussian noise has second differences of variance 6. Samples of
    # a trained model must be far straighter than noise.
    mc, _, planner, state, _ = trained
    b = 64
    start = sample_batch(dataset, jax.random.PRNGKey(2), b).observations[:, 0]  # [B, obs]
    inp = schedule_lib.inpaint_states(b, HORIZON, mc.transition_dim, {0: start})
    cond = jnp.full((b, 1), 0.0)
    out = sampling.sample_from_scratch(
        planner.diffusion,
        state.ema_params.denoiser,
        jax.random.PRNGKey(0),
        (b, HORIZON, mc.transition_dim),
        cond=cond,
        inpaint=inp,
        guidance_w=1.2,
        temperature=0.5,
    )
    second = lambda x: jnp.mean(jnp.square(x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]))
    noise = jax.random.normal(jax.random.PRNGKey(1), out.x0.shape)
    assert float(second(out.x0)) < 0.1 * float(second(noise))
    np.testing.assert_array_equal(out.x0[:, 0], start)


def test_loss_weights_zero_on_inpainted_and_action_weight():
    mc = tiny_model(include_actions=True, condition="goal")
    w = training.loss_weights(mc, training.TrainConfig(action_weight=10.0))
    assert w.shape == (HORIZON, 4)
    np.testing.assert_array_equal(w[0], [10.0, 10.0, 0.0, 0.0])  # a_0 weighted, s_0 known
    np.testing.assert_array_equal(w[-1], [1.0, 1.0, 0.0, 0.0])  # goal state known
    np.testing.assert_array_equal(w[1:-1], 1.0)


def _fresh(mc, tc):
    return training.init_train_state(mc, tc)


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_keep_period_keeps_multiples_besides_the_newest_three(tmp_path, dataset):
    mc = tiny_model()
    tc = dataclasses.replace(TC_SMALL, keep_period=2)  # not part of the step
    step = _small_step(mc)

    def save(s):
        norms = {"observations": dataset.obs_normalizer}
        ckpt.save_checkpoint(str(tmp_path), s, model_config=mc, train_config=tc, normalizers=norms)

    training.run_training(step, _fresh(mc, tc), dataset, 9, save_every=1, save_fn=save)
    kept = sorted(int(d) for d in os.listdir(tmp_path / ckpt.CHECKPOINT_SUBDIR) if d.isdigit())
    assert kept == [2, 4, 6, 7, 8, 9]  # multiples of 2, and the newest three


def test_exact_resume(tmp_path, dataset):
    mc = tiny_model()
    tc = TC_SMALL
    step = _small_step(mc)
    straight, _ = training.run_training(step, _fresh(mc, tc), dataset, 6, log_every=100)

    def save(s):
        ckpt.save_checkpoint(
            str(tmp_path),
            s,
            model_config=mc,
            train_config=tc,
            normalizers={"observations": dataset.obs_normalizer},
        )

    training.run_training(step, _fresh(mc, tc), dataset, 3, save_fn=save)
    assert ckpt.latest_step(str(tmp_path)) == 3
    restored, meta = ckpt.restore_train_state(str(tmp_path), _fresh(mc, tc))
    assert int(restored.step) == 3
    assert meta["model_config"] == mc.to_dict()
    resumed, _ = training.run_training(step, restored, dataset, 6)
    _leaves_equal(straight.params, resumed.params)
    _leaves_equal(straight.ema_params, resumed.ema_params)
    _leaves_equal(straight.opt_state, resumed.opt_state)


def test_wall_budget_stops_and_saves(dataset):
    mc = tiny_model()
    tc = TC_SMALL
    step = _small_step(mc)
    saved = []
    # Any positive budget has run out by the first log point (step 1 with log_every=1).
    state, history = training.run_training(
        step, _fresh(mc, tc), dataset, 6, log_every=1, save_fn=saved.append, max_wall_s=1e-9
    )
    assert int(state.step) == 1
    assert [h["step"] for h in history] == [1]
    assert [int(s.step) for s in saved] == [1]
    with pytest.raises(ValueError, match="max_wall_s=0"):
        training.run_training(step, state, dataset, 6, max_wall_s=0)


def test_summary_fn_writes_the_logged_history_to_tensorboard(dataset, tmp_path):
    mc = tiny_model()
    tc = TC_SMALL
    step = _small_step(mc)
    writer = summaries.make_writer(str(tmp_path))
    fn = summaries.make_train_summary_fn(writer, tc, mc.use_inverse_dynamics)
    _, history = training.run_training(step, _fresh(mc, tc), dataset, 6, log_every=2, summary_fn=fn)
    writer.close()
    got = summaries.read_summaries(str(tmp_path)).scalars
    assert [h["step"] for h in history] == [2, 4, 6]
    for key, tag in summaries.TRAIN_TAGS.items():  # simple_value is a float32
        assert got[tag] == {h["step"]: float(np.float32(h[key])) for h in history}, tag
    assert got["train/learning_rate"] == dict.fromkeys(
        (2, 4, 6), float(np.float32(tc.learning_rate))
    )
    # EMA decay of each log point's last step: step 2 ran from state.step = 1 < ema_start = 2
    # (decay 0, the EMA copies the params), steps 4 and 6 with ema_decay = 0.5.
    assert got["train/ema_decay"] == {2: 0.0, 4: 0.5, 6: 0.5}


def test_same_seed_same_training(dataset):
    mc = tiny_model()
    tc = TC_SMALL
    step = _small_step(mc)
    a, _ = training.run_training(step, _fresh(mc, tc), dataset, 2)
    b, _ = training.run_training(step, _fresh(mc, tc), dataset, 2)
    _leaves_equal(a.params, b.params)
    # Were the step's keys ignored, the equality above would hold all the same. The same
    # params at another step count draw another batch and noise (fold_in(root, step)):
    # another loss, by about the batch-to-batch spread.
    _, m0 = step(_fresh(mc, tc), dataset)
    _, m5 = step(_fresh(mc, tc).replace(step=jnp.int32(5)), dataset)
    assert abs(float(m5["loss"]) - float(m0["loss"])) > 1e-3 * float(m0["loss"])
    tc2 = training.TrainConfig(batch_size=8, num_steps=6, ema_start=2, ema_decay=0.5, seed=1)
    c = _fresh(mc, tc2)
    assert not np.allclose(jax.tree.leaves(c.params)[0], jax.tree.leaves(_fresh(mc, tc).params)[0])


@pytest.fixture(scope="module")
def saved_workdir(tmp_path_factory, dataset):
    workdir = str(tmp_path_factory.mktemp("ckpt"))
    mc = tiny_model()
    tc = TC_SMALL
    step = _small_step(mc)
    state, _ = training.run_training(step, _fresh(mc, tc), dataset, 1)
    ckpt.save_checkpoint(
        workdir,
        state,
        model_config=mc,
        train_config=tc,
        normalizers={"observations": dataset.obs_normalizer, "actions": dataset.act_normalizer},
        extra={"dataset": "toy-lines"},
    )
    return workdir, mc, state, dataset


def test_checkpoint_round_trip_load_planner(saved_workdir, tmp_path):
    workdir, mc, state, dataset = saved_workdir
    loaded = ckpt.load_checkpoint(workdir)
    assert loaded.config == mc
    assert loaded.meta["extra"] == {"dataset": "toy-lines"}
    _leaves_equal(loaded.params, state.ema_params)
    x = jnp.linspace(-1, 1, 6).reshape(3, 2)
    np.testing.assert_allclose(
        loaded.normalizers["observations"].normalize(x), dataset.obs_normalizer.normalize(x)
    )
    # Exported (parameters-only) checkpoints load the same way but cannot resume.
    out = str(tmp_path / "export")
    ckpt.export_planner(workdir, out)
    exported = ckpt.load_checkpoint(out)
    _leaves_equal(exported.params, state.ema_params)
    with pytest.raises(ValueError, match="cannot resume"):
        ckpt.restore_train_state(out, _fresh(mc, training.TrainConfig()))
    # A float16 export loads as float32 weights equal to the float16 rounding of the EMA.
    ckpt.export_planner(workdir, str(tmp_path / "half"), dtype="float16")
    half = ckpt.load_checkpoint(str(tmp_path / "half"))
    assert half.meta["param_dtype"] == "float16"
    for got, want in zip(
        jax.tree.leaves(half.params), jax.tree.leaves(state.ema_params), strict=True
    ):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, np.asarray(want, np.float16).astype(np.float32))
    with pytest.raises(ValueError, match="bfloat8"):
        ckpt.export_planner(workdir, str(tmp_path / "bad"), dtype="bfloat8")


def test_missing_and_empty_checkpoint_dirs(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ckpt.load_checkpoint(str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        ckpt.load_checkpoint(str(tmp_path))


def test_truncated_checkpoint(saved_workdir, tmp_path):
    workdir, *_ = saved_workdir
    broken = str(tmp_path / "broken")
    shutil.copytree(workdir, broken)
    step_dir = os.path.join(broken, "checkpoints", str(ckpt.latest_step(broken)))
    shutil.rmtree(os.path.join(step_dir, "state"))
    with pytest.raises(ValueError, match="truncated"):
        ckpt.load_checkpoint(broken)
    shutil.rmtree(os.path.join(step_dir, "meta"))
    with pytest.raises(ValueError, match="not an rdm_jax planner checkpoint"):
        ckpt.load_checkpoint(broken)


def test_foreign_checkpoint(tmp_path):
    # An orbax checkpoint written by someone else: a step folder with other items.
    import orbax.checkpoint as ocp

    root = str(tmp_path / "foreign")
    with ocp.CheckpointManager(
        root, options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False)
    ) as mgr:
        mgr.save(1, args=ocp.args.Composite(meta=ocp.args.JsonSave({"format": "other/v9"})))
        mgr.wait_until_finished()
    with pytest.raises(ValueError, match="format 'other/v9'"):
        ckpt.load_checkpoint(root)


def test_restore_into_other_model_fails_clearly(saved_workdir):
    workdir, *_ = saved_workdir
    other = tiny_model(dim=16)
    with pytest.raises(ValueError, match="does not match"):
        ckpt.restore_train_state(workdir, _fresh(other, training.TrainConfig()))
    with pytest.raises(ValueError, match=r"dim: saved 8 vs requested 16"):
        ckpt.check_workdir_config(workdir, other)


def test_model_config_errors():
    with pytest.raises(ValueError, match="horizon"):
        tiny_model(horizon=7)
    with pytest.raises(ValueError, match="Unknown condition 'reward'"):
        tiny_model(condition="reward")
    with pytest.raises(ValueError, match="use_inverse_dynamics"):
        tiny_model(use_inverse_dynamics=False)
    with pytest.raises(ValueError, match="Unknown ModelConfig keys"):
        model_lib.ModelConfig.from_dict({**tiny_model().to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match=r"matmul_dtype 'float16'; expected one of"):
        tiny_model(matmul_dtype="float16")
    mc = tiny_model()
    with pytest.raises(ValueError, match="obs_dim"):
        model_lib.check_env_dims(mc, obs_dim=11, act_dim=2)
    with pytest.raises(ValueError, match="act_dim"):
        model_lib.check_env_dims(mc, obs_dim=2, act_dim=3)
    model_lib.check_env_dims(mc, obs_dim=2, act_dim=2)


@pytest.mark.parametrize("architecture", ["unet", "mlp"])
def test_bf16_matmul_model_samples_with_float32_params(architecture):
    # A run-time choice: the same params, the bf16-operand convs or MLP layers (test_networks
    # checks their arithmetic and closeness; BUILD_NOTES.md the trained nets'), and a config
    # that round-trips (checkpoints save it).
    mlp = dict(mlp_width=32, mlp_depth=2, dim=8) if architecture == "mlp" else {}
    mc = tiny_model(architecture=architecture, **mlp)
    mixed = dataclasses.replace(mc, matmul_dtype="bfloat16")
    assert model_lib.ModelConfig.from_dict(mixed.to_dict()) == mixed
    params = model_lib.init_params(mc, jax.random.PRNGKey(0)).denoiser
    assert jax.tree.structure(params) == jax.tree.structure(
        model_lib.init_params(mixed, jax.random.PRNGKey(0)).denoiser
    )
    x = jax.random.normal(jax.random.PRNGKey(1), (3, mc.horizon, mc.transition_dim))
    t = jnp.array([0, 4, 9], jnp.int32)
    f32 = model_lib.build_model(mc).diffusion.apply_fn(params, x, t)
    bf16 = model_lib.build_model(mixed).diffusion.apply_fn(params, x, t)
    shared = dict(
        horizon=mc.horizon,
        transition_dim=mc.transition_dim,
        dim=mc.dim,
        cond_dim=mc.cond_dim,
        matmul_dtype=jnp.bfloat16,
    )
    if architecture == "mlp":
        net = networks.TrajectoryMLP(**shared, width=mc.mlp_width, depth=mc.mlp_depth)
    else:
        net = networks.TemporalUnet(**shared, dim_mults=mc.dim_mults)
    np.testing.assert_array_equal(bf16, net.apply(params, x, t))  # wired to the network
    assert bf16.dtype == jnp.float32 and float(jnp.max(jnp.abs(bf16 - f32))) > 0


def test_steps_per_call_trains_like_single_steps(dataset):
    # One call of K scanned steps draws the batches and noise of steps s..s+K-1 from
    # fold_in(root, step) like K single calls, so 2 calls of 3 steps see the same losses as
    # 6 calls of 1 step. Wrong batch keys would change the losses by the batch-to-batch
    # spread, ~10%, not ~1e-4. Parameters agree only up to Adam's sign flips: its first
    # updates are ±lr for near-zero gradients, whose sign float reassociation can flip, so
    # a few parameters differ by up to 2 lr per step (7.6 lr seen), the rest by ~1e-4 lr.
    mc = tiny_model()
    planner = model_lib.build_model(mc)
    single = _small_step(mc)
    a, hist_a = training.run_training(single, _fresh(mc, TC_SMALL), dataset, 6, log_every=1)
    tc3 = training.TrainConfig(**{**TC_SMALL.to_dict(), "steps_per_call": 3})
    multi = training.make_train_step(planner, tc3)
    b, hist = training.run_training(
        multi, _fresh(mc, tc3), dataset, 6, log_every=3, steps_per_call=3
    )
    assert int(b.step) == 6 and [h["step"] for h in hist] == [3, 6]
    for i, h in enumerate(hist):
        want = np.mean([x["loss"] for x in hist_a[3 * i : 3 * i + 3]])
        np.testing.assert_allclose(h["loss"], want, rtol=2e-3)
    lr = TC_SMALL.learning_rate
    pairs = zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True)
    diff = np.concatenate([np.abs(np.asarray(x) - np.asarray(y)).ravel() for x, y in pairs])
    assert diff.max() <= 2 * 6 * lr  # 0.4 % of them beyond 0.1 lr when measured
    assert np.mean(diff > 0.1 * lr) < 0.02, np.mean(diff > 0.1 * lr)
    with pytest.raises(ValueError, match="steps_per_call=3 does not divide log_every=2"):
        training.run_training(multi, b, dataset, 12, log_every=2, steps_per_call=3)
    with pytest.raises(ValueError, match="steps_per_call=0"):
        training.make_train_step(planner, training.TrainConfig(steps_per_call=0))


def test_inv_pairs_subsample_trains_inverse_dynamics(dataset):
    # With inv_pairs the inverse-dynamics loss uses a random subsample of the batch's pairs:
    # a different (noisier) loss value than all pairs, but the same diffusion loss.
    mc = tiny_model()
    planner = model_lib.build_model(mc)
    params = _fresh(mc, TC_SMALL).params
    batch = sample_batch(dataset, jax.random.PRNGKey(0), 8)
    key = jax.random.PRNGKey(1)
    sub_tc = training.TrainConfig(**{**TC_SMALL.to_dict(), "inv_pairs": 5})
    # Jitted: one compile per config instead of one per op of the U-Net.
    losses = jax.jit(functools.partial(training.compute_losses, planner), static_argnums=3)
    _, full = losses(params, key, batch, TC_SMALL)
    _, sub = losses(params, key, batch, sub_tc)
    np.testing.assert_allclose(sub["diffusion_loss"], full["diffusion_loss"], rtol=1e-6)
    assert float(sub["inv_loss"]) != float(full["inv_loss"])
    # Reference: the per-pair squared error of a_t from (s_t, s_t+1), averaged over the
    # action dims, for every valid pair of the batch. All pairs: their mean; 5 drawn pairs:
    # a mean of 5 of them, so inside their range.
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    flat = lambda x: x.reshape(-1, x.shape[-1])
    pred = planner.inv_apply(params.inverse_dynamics, flat(obs[:, :-1]), flat(obs[:, 1:]))
    err = np.mean(np.square(np.asarray(pred) - flat(act[:, :-1])), axis=-1)
    valid = np.asarray(batch.valid)
    err = err[(valid[:, :-1] & valid[:, 1:]).ravel()]
    np.testing.assert_allclose(float(full["inv_loss"]), err.mean(), rtol=1e-5)
    assert err.min() * (1 - 1e-5) <= float(sub["inv_loss"]) <= err.max() * (1 + 1e-5)


def test_mlp_denoiser_trains_and_samples(dataset):
    # The MLP denoiser is a drop-in for the U-Net: same call, same planner pieces. A short
    # training run on straight-line windows must lower the loss clearly.
    mc = tiny_model(architecture="mlp", mlp_width=64, mlp_depth=2, predict_epsilon=False)
    tc = training.TrainConfig(
        learning_rate=2e-3, batch_size=32, num_steps=150, ema_decay=0.9, ema_start=20
    )
    planner = model_lib.build_model(mc)
    state, hist = training.run_training(
        training.make_train_step(planner, tc), _fresh(mc, tc), dataset, 150, log_every=25
    )
    assert hist[-1]["diffusion_loss"] < 0.5 * hist[0]["diffusion_loss"], hist
    x = jnp.zeros((3, HORIZON, mc.transition_dim))
    out = planner.diffusion.apply_fn(
        state.params.denoiser, x, jnp.zeros((3,), jnp.int32), jnp.ones((3, 1)), None
    )
    assert out.shape == (3, HORIZON, mc.transition_dim)
    with pytest.raises(ValueError, match=r"x has shape \(3, 4, 2\)"):
        planner.diffusion.apply_fn(
            state.params.denoiser, x[:, :4], jnp.zeros((3,), jnp.int32), None, None
        )


def test_architecture_is_validated():
    with pytest.raises(ValueError, match="Unknown architecture 'transformer'"):
        tiny_model(architecture="transformer")
    # The MLP has no pooling, so any horizon works (the U-Net needs H divisible by 2).
    assert tiny_model(architecture="mlp", horizon=7).horizon == 7
    with pytest.raises(ValueError, match="horizon 7 is not divisible"):
        tiny_model(horizon=7)
