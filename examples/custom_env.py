"""RDM's planner and replanning on your own brax `Env`, inside your own `lax.scan`.

    python examples/custom_env.py [--steps=400] [--episode_length=64] [--episodes=4]
                                  [--seed=0] [--architecture=mlp|unet]

What it shows, end to end in one file (about 30 s on one CPU core):

1. `PointMass`, a 2-D damped point mass pushed toward the origin: a brax `Env` written
   here in plain `jax.numpy` (nothing from `rdm_jax.envs`). Part way through every episode
   a gust kicks the mass, so a plan made before the gust stops matching what happens.
2. Offline data from a noisy PD behaviour policy, rolled out with `vmap` × `lax.scan`,
   handed to `rdm_jax` in memory: `TransitionData` → `make_sequence_dataset` (windows of
   H steps, normalizers fitted on the data). No HDF5 file is written.
3. A tiny Decision-Diffuser-style planner (states only + an inverse-dynamics model; an MLP
   denoiser, or with `--architecture=unet` a U-Net of width 8; H = 16, N = 20 diffusion
   steps) trained with `training.make_train_step` / `run_training`.
4. RDM replanning thresholds calibrated from the KL of fresh plans
   (`planner.fresh_plan_kl` + `replan.thresholds_from_kl`).
5. The episode loop is YOUR `jax.lax.scan`: its body calls the library's pure, single-step
   `planner.step(params, planner_state, obs)` (observe → likelihood → keep / repair with
   future context / replan from scratch → action) and then your env's `step`. The same scan
   runs RDM and, for comparison, open-loop Diffuser-style planning (replan only when the
   plan is used up) on the same model and episode seeds.

Everything is a pure function of explicit seeds: the same `--seed` gives the same numbers.
`rdm_jax.rollout.make_runner` packages the same loop (with done-handling and batching);
this example writes it out to show the per-step API.
"""

# `import rdm_jax` first: it silences MuJoCo's notice about its optional GPU backend, which
# `brax` would otherwise print on import.
import rdm_jax  # noqa: F401, I001

import argparse
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import replan, training
from rdm_jax.data import SequenceConfig, TransitionData, make_sequence_dataset

GOAL = (0.0, 0.0)
# Tiny denoisers: an MLP over the flattened plan (compiles fastest on a CPU), or Diffuser's
# temporal U-Net.
ARCHITECTURES = {
    "mlp": dict(architecture="mlp", dim=8, mlp_width=128, mlp_depth=2),
    "unet": dict(architecture="unet", dim=8, dim_mults=(1, 2)),
}

# ---------------------------------------------------------------------------------------
# 1. The user's own environment.
# ---------------------------------------------------------------------------------------


class PointMass(Env):
    """A damped 2-D point mass; the action is a force; reward −‖position − goal‖.

    obs = (x, y, vx, vy) [4]; action [2] in [−1, 1] (clipped).
    v' = (1 − c·dt)·v + dt·F·a (plus `gust` at step `gust_step`), p' = p + dt·v'.
    Episodes start at rest at a uniform position in [−1, 1]²; `done` is always 0 (fixed-
    length episodes).

    Args:
      dt: time step; damping: c; force: F.
      gust_step: the step (0-based) whose velocity update adds `gust`; −1 = never.
      gust: [2] velocity kick of the gust.
    """

    def __init__(self, dt=0.1, damping=1.0, force=2.0, gust_step=-1, gust=(0.0, 0.0)):
        self.dt, self.damping, self.force = float(dt), float(damping), float(force)
        self.gust_step = int(gust_step)
        self.gust = jnp.asarray(gust, jnp.float32)
        self.goal = jnp.asarray(GOAL, jnp.float32)

    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jnp"

    def reset(self, rng: jax.Array) -> State:
        """rng: PRNG key → State with obs [4] (the pipeline state is the obs itself)."""
        pos = jax.random.uniform(rng, (2,), jnp.float32, -1.0, 1.0)
        obs = jnp.concatenate([pos, jnp.zeros(2, jnp.float32)])
        zero = jnp.zeros((), jnp.float32)
        return State(obs, obs, zero, zero, {}, {"t": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        """State, action [2] → next State (reward [], done [])."""
        a = jnp.clip(action, -1.0, 1.0)
        pos, vel = state.obs[:2], state.obs[2:]
        t = state.info["t"]
        kick = jnp.where(t == self.gust_step, self.gust, 0.0)
        vel = (1.0 - self.damping * self.dt) * vel + self.dt * self.force * a + kick
        pos = pos + self.dt * vel
        obs = jnp.concatenate([pos, vel])
        reward = -jnp.linalg.norm(pos - self.goal)
        return state.replace(
            pipeline_state=obs, obs=obs, reward=reward, info={**state.info, "t": t + 1}
        )


# ---------------------------------------------------------------------------------------
# 2. Offline data from a noisy behaviour policy.
# ---------------------------------------------------------------------------------------


def behaviour_policy(obs: jax.Array, key: jax.Array, gains: jax.Array) -> jax.Array:
    """Noisy PD toward the goal: obs [4], gains [2] (kp, kd) → action [2] in [−1, 1]."""
    pd = gains[0] * (jnp.asarray(GOAL) - obs[:2]) - gains[1] * obs[2:]
    return jnp.clip(pd + 0.3 * jax.random.normal(key, (2,)), -1.0, 1.0)


def collect(env: Env, key: jax.Array, n_episodes: int, length: int) -> TransitionData:
    """Rolls out `n_episodes` × `length` steps (vmap over episodes, scan over time).

    Returns:
      TransitionData with observations [N, 4], actions [N, 2], rewards [N], terminals [N]
      (all False) and timeouts [N] (True at each episode's last step), N = n_episodes·length.
    """

    def episode(k):
        reset_key, gain_key, noise_key = jax.random.split(k, 3)
        # Per-episode gains: some episodes approach fast, some overshoot, some dawdle.
        gains = jax.random.uniform(gain_key, (2,), minval=jnp.array([0.5, 0.2]), maxval=2.0)

        def body(state, k_t):
            a = behaviour_policy(state.obs, k_t, gains)
            nxt = env.step(state, a)
            return nxt, (state.obs, a, nxt.reward)

        keys = jax.random.split(noise_key, length)
        _, out = jax.lax.scan(body, env.reset(reset_key), keys)
        return out  # ([T, 4], [T, 2], [T])

    obs, act, rew = jax.jit(jax.vmap(episode))(jax.random.split(key, n_episodes))
    timeouts = np.zeros((n_episodes, length), bool)
    timeouts[:, -1] = True
    return TransitionData(
        observations=np.asarray(obs).reshape(-1, env.observation_size),
        actions=np.asarray(act).reshape(-1, env.action_size),
        rewards=np.asarray(rew).reshape(-1),
        terminals=np.zeros(n_episodes * length, bool),
        timeouts=timeouts.reshape(-1),
    )


# ---------------------------------------------------------------------------------------
# 5. RDM in the user's own lax.scan (steps 3 and 4, training and calibration, are in `run`).
# ---------------------------------------------------------------------------------------


class EpisodeOut(NamedTuple):
    """One episode of the user's scan ([T, ...] per step; batched: [B, T, ...]).

    Attributes:
      obs: [T, 4] observation before each step; action: [T, 2]; reward: [T];
      decision: [T] int32 `replan.Decision` (0 keep, 1 future, 2 scratch);
      kl: [T] plan likelihood L_t (NaN where not computed); forwards: [T] denoiser forwards;
      counts: [4] the planner state's own decision counters at the end.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    decision: jax.Array
    kl: jax.Array
    forwards: jax.Array
    counts: jax.Array


def make_episode(env: Env, plan: planner_lib.Planner, length: int):
    """The user's episode: `episode(params, key) -> EpisodeOut` ([T = length, ...]).

    The scan body is the whole integration: one call of the library's pure `plan.step`
    (which decides keep / future-context repair / scratch from the plan's likelihood and
    returns an action) and one call of the env's `step`. `PointMass` never ends an episode
    early; for an env that does, skip steps after `done` with a `lax.cond` (as
    `rdm_jax.rollout.make_episode_fn` does).
    """

    def episode(params, key: jax.Array) -> EpisodeOut:
        env_key, plan_key = jax.random.split(key)

        def body(carry, _):
            env_state, plan_state = carry
            action, plan_state, info = plan.step(params, plan_state, env_state.obs)
            next_state = env.step(env_state, action)
            out = (env_state.obs, action, next_state.reward, info.decision, info.kl)
            return (next_state, plan_state), (*out, info.forwards)

        carry = (env.reset(env_key), plan.init(plan_key))
        (_, plan_state), per_step = jax.lax.scan(body, carry, None, length=length)
        return EpisodeOut(*per_step, counts=plan_state.counts)

    return episode


class Result(NamedTuple):
    """What `main` returns (numpy).

    Attributes:
      rdm, open_loop: EpisodeOut of each method, [B, T, ...] (B = episodes).
      returns: {"rdm": [B], "open_loop": [B]} episode returns.
      thresholds: (future, scratch) RDM thresholds in nats.
      gust_step: the step whose env.step kicks the mass.
      train_loss: final training loss.
      seconds: wall time of the whole run.
    """

    rdm: EpisodeOut
    open_loop: EpisodeOut
    returns: dict
    thresholds: tuple
    gust_step: int
    train_loss: float
    seconds: float


def run(
    steps: int = 400,
    episode_length: int = 64,
    episodes: int = 4,
    seed: int = 0,
    data_episodes: int = 64,
    data_length: int = 48,
    architecture: str = "mlp",
    verbose: bool = True,
) -> Result:
    """Data → training → calibration → RDM and open-loop episodes in the user's scan.

    Args:
      steps: training steps of the planner.
      episode_length: T, env steps of each evaluation episode (the gust hits at T // 4).
      episodes: B, evaluation episodes per method (same seeds for both).
      seed: root seed of everything (data, training, calibration, episodes).
      data_episodes, data_length: size of the offline dataset (episodes × steps).
      architecture: the denoiser, a key of `ARCHITECTURES`.
      verbose: print progress and the summary.
    """
    t0 = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    data_key, calib_key, eval_key = jax.random.split(jax.random.PRNGKey(seed), 3)

    # 2. Data, in memory: flat transitions → training windows of H steps + normalizers.
    env = PointMass()
    data = collect(env, data_key, data_episodes, data_length)
    horizon = 16
    dataset = make_sequence_dataset(
        data, SequenceConfig(horizon=horizon, max_path_length=data_length)
    )
    say(f"data: {data.num_transitions} transitions, {dataset.num_windows} windows")

    # 3. A tiny states-only planner + inverse dynamics.
    mc = model_lib.ModelConfig(
        env_name="pointmass",
        obs_dim=env.observation_size,
        act_dim=env.action_size,
        horizon=horizon,
        n_diffusion_steps=20,
        inv_hidden_dim=64,
        **ARCHITECTURES[architecture],
    )
    # ema_start=steps: the EMA just copies the parameters (too few steps for averaging).
    tc = training.TrainConfig(
        learning_rate=1e-3, batch_size=32, num_steps=steps, ema_start=steps, seed=seed
    )
    model = model_lib.build_model(mc)
    state = training.init_train_state(mc, tc)
    state, history = training.run_training(
        training.make_train_step(model, tc), state, dataset, steps, log_every=steps
    )
    params = state.ema_params  # model.PlannerParams (denoiser, inverse dynamics)
    normalizers = {"observations": dataset.obs_normalizer, "actions": dataset.act_normalizer}
    say(f"trained {steps} steps: loss {history[-1]['loss']:.4f}")

    # 4. Calibrate RDM's thresholds on fresh plans from reset states (no gust there).
    base = replan.ReplanConfig(method="rdm", n_scratch=20, n_future=5, kl_steps=(5, 10, 15))
    starts = jax.vmap(lambda k: env.reset(k).obs)(jax.random.split(calib_key, 32))
    kl = planner_lib.fresh_plan_kl(
        planner_lib.make_planner(model, normalizers, base), params, starts, calib_key
    )
    future, scratch = replan.thresholds_from_kl(np.asarray(kl), 0.9, 0.99)
    say(f"calibrated thresholds: future {future:.3f}, scratch {scratch:.3f} nats")

    # 5. The user's scan with RDM, and with open-loop planning for comparison.
    configs = {
        "rdm": replan.ReplanConfig(
            method="rdm",
            n_scratch=20,
            n_future=5,
            kl_steps=(5, 10, 15),
            future_threshold=future,
            scratch_threshold=scratch,
        ),
        # Diffuser with scratch_interval 0: replans only when the plan runs out.
        "open_loop": replan.ReplanConfig(method="diffuser", n_scratch=20),
    }
    gust_step = episode_length // 4
    eval_env = PointMass(gust_step=gust_step, gust=(1.5, -1.5))
    keys = jax.random.split(eval_key, episodes)
    outs = {}
    for name, cfg in configs.items():
        plan = planner_lib.make_planner(model, normalizers, cfg)
        episode = make_episode(eval_env, plan, episode_length)
        # lax.map: one episode at a time, so only the replanning branch taken is computed.
        run_all = jax.jit(lambda p, ks, ep=episode: jax.lax.map(lambda k: ep(p, k), ks))
        outs[name] = jax.tree.map(np.asarray, run_all(params, keys))
    returns = {name: out.reward.sum(axis=1) for name, out in outs.items()}

    seconds = time.perf_counter() - t0
    for name, out in outs.items():
        counts = out.counts.mean(axis=0)
        say(
            f"{name:>9}: return {returns[name].mean():8.2f} ± {returns[name].std():.2f}  "
            f"keep {counts[0]:.1f}  future {counts[1]:.1f}  scratch {counts[2]:.1f}  "
            f"denoiser forwards {out.forwards.sum(axis=1).mean():.0f}  (means over "
            f"{episodes} episodes of {episode_length} steps)"
        )
    # The gust acts in step `gust_step`'s env.step, so step gust_step + 1 observes it.
    after = outs["rdm"].kl[:, gust_step + 1]
    replanned = (outs["rdm"].decision[:, gust_step + 1 : gust_step + 3] > 0).any(axis=1)
    say(
        f"RDM right after the gust (step {gust_step + 1}): KL {np.nanmean(after):.3f} nats "
        f"(episode median {np.nanmedian(outs['rdm'].kl):.3f}); replanned within 2 steps in "
        f"{int(replanned.sum())}/{episodes} episodes"
    )
    say(f"total {seconds:.1f} s")
    return Result(
        rdm=outs["rdm"],
        open_loop=outs["open_loop"],
        returns=returns,
        thresholds=(future, scratch),
        gust_step=gust_step,
        train_loss=float(history[-1]["loss"]),
        seconds=seconds,
    )


def main(argv: list[str] | None = None) -> Result:
    """Parses `argv` (default: the command line) and calls `run`."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=400, help="planner training steps")
    p.add_argument("--episode_length", type=int, default=64, help="env steps per episode")
    p.add_argument("--episodes", type=int, default=4, help="evaluation episodes per method")
    p.add_argument("--seed", type=int, default=0, help="root seed")
    p.add_argument(
        "--architecture",
        choices=sorted(ARCHITECTURES),
        default="mlp",
        help="denoiser; the U-Net takes about twice as long on a CPU (mostly compiling)",
    )
    a = p.parse_args(argv)
    return run(
        steps=a.steps,
        episode_length=a.episode_length,
        episodes=a.episodes,
        seed=a.seed,
        architecture=a.architecture,
    )


if __name__ == "__main__":
    main()
