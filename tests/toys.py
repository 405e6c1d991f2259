"""Small generated datasets for tests (no env, no download)."""

import numpy as np

from rdm_jax.data import TransitionData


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
