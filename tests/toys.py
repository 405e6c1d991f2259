"""Shared test helpers: small generated datasets (no env, no download) and the oracle planner.

The oracle planner (`oracle_model`, `make`) is a hand-set "network" that knows one
straight-line trajectory x* (`X_STAR`): it returns the ε that makes its τ⁰ estimate exactly
x*. Sampling then returns x* (inpainted), its KL is 0 for x* and positive for any plan that
deviates, and the inverse dynamics a = s_{t+1} − s_t of the point env (`POINT`) follow the
plan exactly. Used by test_planner, test_evaluation, test_calibration, test_scheduler and
test_sharding; the evaluation fixture (`EVAL_*`) by test_evaluation and test_report; the
tiny trainable model (`tiny_model`) by test_training and test_sharding.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import checkpoint as ckpt
from rdm_jax import denoiser as denoiser_lib
from rdm_jax import evaluation
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import LimitsNormalizer, TransitionData
from rdm_jax.envs import toy


def line_dataset(
    n_episodes: int = 16, length: int = 24, obs_dim: int = 2, seed: int = 0
) -> TransitionData:
    """Point masses moving in straight lines: s_{t+1} = s_t + a, a constant per episode.

    Observations [N, obs_dim] start in [-1, 1]; actions [N, obs_dim] in [-0.05, 0.05];
    reward = a[0]; the last step of every episode is a timeout.
    """
    rng = np.random.default_rng(seed)
    obs, act = [], []
    for _ in range(n_episodes):
        s0 = rng.uniform(-1, 1, obs_dim)
        a = rng.uniform(-0.05, 0.05, obs_dim)
        t = np.arange(length)[:, None]
        obs.append(s0 + t * a)
        act.append(np.tile(a, (length, 1)))
    obs = np.concatenate(obs).astype(np.float32)
    act = np.concatenate(act).astype(np.float32)
    timeouts = np.zeros(len(obs), bool)
    timeouts[length - 1 :: length] = True
    return TransitionData(
        observations=obs,
        actions=act,
        rewards=act[:, 0].copy(),
        terminals=np.zeros(len(obs), bool),
        timeouts=timeouts,
    )


# --- The oracle planner on the point env ---------------------------------------------------

H, DIM, N = 8, 2, 10
X_STAR = jnp.stack([jnp.linspace(0.0, 0.7, H), jnp.linspace(0.0, -0.35, H)], axis=1)  # [H, 2]
KL_STEPS = (2, 4, 6)


def oracle_model():
    """A DiffusionModel (H = 8, obs = act = 2, N = 10) whose denoiser's τ⁰ estimate is x*."""
    sched = schedule_lib.cosine_schedule(N)

    def apply(params, x, t, cond, cond_mask):
        del params, cond, cond_mask
        ac = sched.alphas_cumprod[t][:, None, None]
        return (x - jnp.sqrt(ac) * X_STAR[None]) / jnp.sqrt(1 - ac)

    mc = model_lib.ModelConfig(
        env_name="point",
        obs_dim=DIM,
        act_dim=DIM,
        horizon=H,
        n_diffusion_steps=N,
        dim=8,
        dim_mults=(1, 2),
        condition="none",
    )
    dif = denoiser_lib.Diffusion(schedule=sched, apply_fn=apply, predict_epsilon=True)
    inv = lambda params, s, s_next: s_next - s
    return model_lib.DiffusionModel(config=mc, diffusion=dif, inv_apply=inv)


P = model_lib.PlannerParams(denoiser={})  # the oracle has no parameters
IDENTITY = {
    "observations": LimitsNormalizer(mins=-jnp.ones(DIM), maxs=jnp.ones(DIM)),
    "actions": LimitsNormalizer(mins=-jnp.ones(DIM), maxs=jnp.ones(DIM)),
}


# The test ReplanConfig of the oracle planner (RDM; other methods by `dataclasses.replace`).
BASE_CONFIG = rp.ReplanConfig(
    method="rdm",
    n_scratch=N,
    n_future=3,
    n_past=3,
    kl_steps=KL_STEPS,
    future_threshold=0.05,
    scratch_threshold=50.0,
    temperature=0.5,
    guidance_w=None,
    past_context=2,
)


def make(method="rdm", **kw):
    """The oracle planner of `method`; `kw` override `BASE_CONFIG`'s fields."""
    cfg = dataclasses.replace(BASE_CONFIG, method=method, **kw)
    return planner_lib.make_planner(oracle_model(), IDENTITY, cfg)


POINT = toy.PointEnv(dim=DIM)


# --- The evaluation fixture: the oracle planner as a checkpoint, three methods, two seeds ---

EVAL_T = 9  # episode length
EVAL_SEEDS = (3, 4)
EVAL_MODEL = oracle_model()
EVAL_LOADED = ckpt.Checkpoint(EVAL_MODEL.config, P, IDENTITY, {"step": 0})
EVAL_SETTINGS = (
    BASE_CONFIG,
    dataclasses.replace(BASE_CONFIG, method="dd", scratch_interval=4, future_interval=2),
    dataclasses.replace(BASE_CONFIG, method="diffuser", scratch_interval=0),
)
# Small start noise: every (seed, episode) starts elsewhere; the plan still leads back to x*.
EVAL_ENV = evaluation.EvalEnv(toy.PointEnv(dim=DIM, reset_noise=0.05), "point", EVAL_T, None)


# --- A tiny trainable model (returns-conditioned U-Net + inverse dynamics, toy env) --------

TINY_HORIZON = 8


def tiny_model(**overrides) -> model_lib.ModelConfig:
    """A ModelConfig small enough to train in seconds on the toy env; `overrides` its fields."""
    kw = dict(
        env_name="toy",
        obs_dim=2,
        act_dim=2,
        horizon=TINY_HORIZON,
        n_diffusion_steps=10,
        predict_epsilon=True,
        clip_denoised=True,
        include_actions=False,
        dim=8,
        dim_mults=(1, 2),
        condition="returns",
        use_inverse_dynamics=True,
        inv_hidden_dim=16,
    )
    kw.update(overrides)
    return model_lib.ModelConfig(**kw)


# --- A hand-set linear denoiser (schedule, sampling and likelihood tests) --------------------


def linear_apply(params, x, t, cond, cond_mask):
    """A tiny hand-set 'network': out = x @ W + b (+ cond term), depends on t weakly.

    x [B, H, D], t [B], cond [B, C] | None, cond_mask [B] | None -> [B, H, D].
    """
    out = x @ params["w"] + params["b"] + 0.01 * t[:, None, None].astype(x.dtype)
    if cond is not None:
        m = jnp.ones((x.shape[0],)) if cond_mask is None else cond_mask
        out = out + (m[:, None] * cond)[:, None, :1] * params["c"]
    return out


def linear_params(d: int) -> dict:
    """Parameters of `linear_apply` for D = d channels: w [d, d], b [d], c scalar."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    return {
        "w": 0.3 * jax.random.normal(k1, (d, d)),
        "b": 0.1 * jax.random.normal(k2, (d,)),
        "c": jnp.float32(0.5),
    }


def linear_diffusion(n=10, predict_epsilon=True, clip=None, apply_fn=linear_apply):
    """`linear_apply` (or `apply_fn`) bound to the cosine schedule of n steps."""
    return denoiser_lib.Diffusion(
        schedule=schedule_lib.cosine_schedule(n),
        apply_fn=apply_fn,
        predict_epsilon=predict_epsilon,
        clip_value=clip,
    )
