"""Training: diffusion + inverse-dynamics losses, EMA, a jitted train step and a resumable loop.

Determinism and exact resume: the key of step s is `fold_in(step_root, s)` (step_root is
split from `PRNGKey(seed)`) and the batch of step s is drawn from it, so training N steps
straight equals K steps, save, restore, N − K steps — the state carries no key and the data
order depends only on s.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from absl import logging
from flax import struct

from rdm_jax import model as model_lib
from rdm_jax import progress as progress_lib
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import sequence
from rdm_jax.enums import Condition


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (saved in every checkpoint)."""

    learning_rate: float = 2e-4  # Adam step size (paper: 2e-4).
    batch_size: int = 64  # trajectories per step (paper: 64).
    num_steps: int = 100_000  # total training steps.
    ema_decay: float = 0.995  # EMA decay per step once EMA has started.
    ema_start: int = 1000  # before this step the EMA copies the parameters.
    action_weight: float = 10.0  # loss weight of the first action (Diffuser; include_actions).
    cond_dropout: float = 0.25  # probability of dropping the returns condition (CFG).
    inv_loss_weight: float = 1.0  # weight of the inverse-dynamics loss.
    # Transition pairs per step for the inverse-dynamics loss, drawn uniformly from the
    # batch's B·(H−1) pairs; 0 = all of them (DD). At large B·H the inverse model can cost as
    # much as the denoiser; a few hundred pairs per step train it as well.
    inv_pairs: int = 0
    grad_clip_norm: float = 0.0  # global-norm gradient clipping; 0 disables.
    seed: int = 0  # root seed of parameter init, batches and diffusion noise.
    log_every: int = 100  # steps between progress logs.
    save_every: int = 5000  # steps between checkpoints (and at the end).
    # Checkpoints at multiples of this step are never deleted (orbax `keep_period`); the
    # newest three are kept besides. 0 keeps only the newest three. Lets a run be scored
    # along its way (a planner's closed-loop score can peak before its loss does).
    keep_period: int = 0
    # Train steps per jitted call (a `lax.scan`; the dataset stays on device): cuts the
    # per-call overhead of small networks. Must divide num_steps, log_every and save_every.
    steps_per_call: int = 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-serializable dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of `to_dict`; unknown keys are an error."""
        return model_lib.dataclass_from_dict(cls, d)


@struct.dataclass
class TrainState:
    """Everything that changes during training.

    Attributes:
      step: int32 scalar, number of completed steps.
      params: `model.PlannerParams` (the denoiser and inverse-dynamics variables).
      ema_params: EMA of `params` (used for planning).
      opt_state: optax state.
    """

    step: jax.Array
    params: Any
    ema_params: Any
    opt_state: Any


def _root_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """(init key, step root key): step s uses fold_in(step root, s)."""
    init_key, step_root = jax.random.split(jax.random.PRNGKey(seed))
    return init_key, step_root


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam, optionally behind global-norm clipping."""
    adam = optax.adam(config.learning_rate)
    if config.grad_clip_norm > 0:
        return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adam)
    return adam


def init_train_state(
    model_config: model_lib.ModelConfig, config: TrainConfig, optimizer=None
) -> TrainState:
    """Initial TrainState from `PRNGKey(config.seed)` (step 0, EMA = params)."""
    optimizer = optimizer or make_optimizer(config)
    init_key, _ = _root_keys(config.seed)
    params = model_lib.init_params(model_config, init_key)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=jax.tree.map(jnp.copy, params),
        opt_state=optimizer.init(params),
    )


def loss_weights(model_config: model_lib.ModelConfig, config: TrainConfig) -> jax.Array:
    """[H, D] per-entry loss weights: 0 on inpainted entries, `action_weight` on a_0."""
    w = jnp.ones((model_config.horizon, model_config.transition_dim), jnp.float32)
    if model_config.include_actions:
        w = w.at[0, : model_config.act_dim].set(config.action_weight)
    return jnp.where(model_lib.condition_mask(model_config), 0.0, w)


def compute_losses(
    planner: model_lib.DiffusionModel,
    params: Any,
    key: jax.Array,
    batch: sequence.Batch,
    config: TrainConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and its parts for one batch.

    Diffusion loss: t ~ U{0..N-1}, τ^t = q_sample(τ⁰, t, ε) with the conditioned entries
    inpainted (as at sampling time), target ε (or τ⁰), weighted MSE over the entries that
    are not inpainted. Inverse-dynamics loss: MSE of a_t from (s_t, s_t+1) over valid,
    unpadded transitions (normalized space).

    Args:
      batch: a `sequence.Batch` with trajectories [B, H, D].

    Returns:
      (loss scalar, {"diffusion_loss", "inv_loss", "loss"}).
    """
    mc = planner.config
    dif = planner.diffusion
    x0 = batch.trajectories
    b = x0.shape[0]
    t_key, noise_key, drop_key = jax.random.split(key, 3)
    pair_key = jax.random.fold_in(key, 1)  # apart, so inv_pairs=0 keeps the old streams
    t = jax.random.randint(t_key, (b,), 0, dif.n_steps)
    noise = jax.random.normal(noise_key, x0.shape, jnp.float32)
    cmask = model_lib.condition_mask(mc)[None]
    xt = schedule_lib.Inpaint(values=x0, mask=cmask).apply(
        schedule_lib.q_sample(dif.schedule, x0, t, noise)
    )
    cond = cond_mask = None
    if mc.condition == Condition.RETURNS:
        cond = batch.returns.reshape(b, 1)
        cond_mask = jax.random.bernoulli(drop_key, 1.0 - config.cond_dropout, (b,)).astype(
            jnp.float32
        )
    out = dif.apply_fn(params.denoiser, xt, t, cond, cond_mask)
    target = noise if dif.predict_epsilon else x0
    w = loss_weights(mc, config)[None]
    diffusion_loss = jnp.sum(w * jnp.square(out - target)) / (b * jnp.sum(w))
    inv_loss = jnp.zeros((), jnp.float32)
    if mc.use_inverse_dynamics:
        s = batch.observations  # [B, H, obs]
        flat = lambda x: x.reshape(-1, x.shape[-1])  # [B*(H-1), k]
        s_t, s_next, a_t = flat(s[:, :-1]), flat(s[:, 1:]), flat(batch.actions[:, :-1])
        pair_ok = (batch.valid[:, :-1] & batch.valid[:, 1:]).reshape(-1, 1).astype(jnp.float32)
        if config.inv_pairs > 0:  # a uniform subsample of the pairs: [inv_pairs, k]
            idx = jax.random.randint(pair_key, (config.inv_pairs,), 0, s_t.shape[0])
            s_t, s_next, a_t, pair_ok = (x[idx] for x in (s_t, s_next, a_t, pair_ok))
        a_pred = planner.inv_apply(params.inverse_dynamics, s_t, s_next)
        err = jnp.square(a_pred - a_t) * pair_ok
        inv_loss = jnp.sum(err) / jnp.maximum(jnp.sum(pair_ok) * mc.act_dim, 1.0)
    loss = diffusion_loss + config.inv_loss_weight * inv_loss
    return loss, {"loss": loss, "diffusion_loss": diffusion_loss, "inv_loss": inv_loss}


def train_step_fn(
    planner: model_lib.DiffusionModel, config: TrainConfig, optimizer=None, *, batch_sharding=None
) -> Callable[[TrainState, sequence.SequenceDataset], tuple[TrainState, dict[str, jax.Array]]]:
    """The (un-jitted) `train_step(state, dataset) -> (state, metrics)`.

    The step draws its own batch and noise from `fold_in(step_root, state.step)`.

    Args:
      batch_sharding: optional sharding of the batch (data parallelism over a mesh, see
        `rdm_jax.sharding`); XLA then reduces the gradients across devices.
    """
    optimizer = optimizer or make_optimizer(config)
    _, root = _root_keys(config.seed)

    def train_step(state: TrainState, dataset: sequence.SequenceDataset):
        key = jax.random.fold_in(root, state.step)
        batch_key, loss_key = jax.random.split(key)
        batch = sequence.sample_batch(dataset, batch_key, config.batch_size)
        if batch_sharding is not None:
            batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
        grad_fn = jax.value_and_grad(compute_losses, argnums=1, has_aux=True)
        (_, metrics), grads = grad_fn(planner, state.params, loss_key, batch, config)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        decay = jnp.where(state.step >= config.ema_start, config.ema_decay, 0.0)
        ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
        metrics["grad_norm"] = optax.tree.norm(grads)
        new_state = TrainState(
            step=state.step + 1, params=params, ema_params=ema, opt_state=opt_state
        )
        return new_state, metrics

    return train_step


def make_train_step(
    planner: model_lib.DiffusionModel, config: TrainConfig, optimizer=None
) -> Callable[[TrainState, sequence.SequenceDataset], tuple[TrainState, dict[str, jax.Array]]]:
    """Returns a jitted `train_step(state, dataset) -> (state, metrics)` (state donated).

    With `config.steps_per_call = K > 1` one call runs K steps under `lax.scan` (each step
    draws its batch from `fold_in(step_root, step)` as before, so K calls of 1 step and one
    call of K steps train alike) and returns the mean of the K steps' metrics.
    """
    step = train_step_fn(planner, config, optimizer)
    k = int(config.steps_per_call)
    if k < 1:
        raise ValueError(f"steps_per_call={config.steps_per_call!r}; expected an integer >= 1.")
    if k == 1:
        return jax.jit(step, donate_argnums=0)

    def multi_step(state: TrainState, dataset: sequence.SequenceDataset):
        state, metrics = jax.lax.scan(lambda s, _: step(s, dataset), state, length=k)
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    return jax.jit(multi_step, donate_argnums=0)


def run_training(
    train_step: Callable,
    state: TrainState,
    dataset: sequence.SequenceDataset,
    num_steps: int,
    *,
    log_every: int = 100,
    save_every: int = 0,
    save_fn: Callable[[TrainState], None] | None = None,
    max_wall_s: float | None = None,
    steps_per_call: int = 1,
    summary_fn: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[TrainState, list[dict[str, float]]]:
    """Runs `train_step` until `state.step == num_steps`, logging progress through absl.

    With `max_wall_s`, training also stops at the first log point after that many seconds
    (then saves): a GPU piece of fixed wall time that a later call resumes exactly.

    Args:
      train_step: from `make_train_step`.
      state: the state to continue from (step may be > 0 after a restore).
      dataset: the SequenceDataset.
      num_steps: the total step count to reach.
      log_every: steps between logs (loss, steps/s, ETA).
      save_every: steps between `save_fn` calls (0: only at the end).
      save_fn: called with the state at save points and at the end.
      max_wall_s: wall-clock budget in seconds (None: none), checked at log points.
      steps_per_call: steps one `train_step` call runs (`TrainConfig.steps_per_call`); it
        must divide the steps to go, `log_every` and `save_every`.
      summary_fn: called at each log point with (step, a copy of the logged row), e.g.
        `rdm_jax.summaries.make_train_summary_fn` (TensorBoard); None: no summaries.

    Returns:
      (final state, list of logged metric dicts with "step").

    Raises:
      ValueError: `max_wall_s` is not positive, or `steps_per_call` does not divide the
        steps to go, `log_every` or `save_every`.
    """
    if max_wall_s is not None and not max_wall_s > 0:
        raise ValueError(f"max_wall_s={max_wall_s!r}; expected a positive number of seconds.")
    start = int(state.step)
    k = steps_per_call
    must_divide = {"steps to go": num_steps - start, "log_every": log_every}
    if save_every:
        must_divide["save_every"] = save_every
    for name, v in must_divide.items():
        if v % k:
            raise ValueError(
                f"steps_per_call={k} does not divide {name}={v} (from step {start} to "
                f"{num_steps}); expected multiples of {k}."
            )
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    bar = progress_lib.Progress("train", num_steps, "steps", start=start, t0=t0)
    for s in range(start, num_steps, k):
        state, metrics = train_step(state, dataset)
        done = s + k
        if done % log_every == 0 or done == num_steps:
            m = {k: float(v) for k, v in metrics.items()}
            m["step"] = done
            elapsed = time.perf_counter() - t0
            rate = (done - start) / max(elapsed, 1e-9)
            m["steps_per_s"] = rate
            history.append(m)
            if summary_fn is not None:
                summary_fn(done, dict(m))
            bar.update(
                done,
                f"loss {m['loss']:.4f} (diff {m['diffusion_loss']:.4f} inv {m['inv_loss']:.4f})",
            )
            if max_wall_s is not None and elapsed >= max_wall_s and done != num_steps:
                bar.close()
                logging.info("Wall budget %.0f s reached at step %d; stopping.", max_wall_s, done)
                break
        if save_fn is not None and save_every and done % save_every == 0 and done != num_steps:
            save_fn(state)
    bar.close()
    if save_fn is not None and int(state.step) > start:
        save_fn(state)
    return state, history
