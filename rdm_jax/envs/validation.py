"""Input checks shared by every environment.

Shape errors are raised at trace time (`ValueError`). NaN/inf actions are not checked
here (that needs a host callback per step under `jit`); wrap the env in
`rdm_jax.envs.wrappers.FiniteActionCheck`, or pass `check_finite_actions=True` to
`rdm_jax.envs.make`, for that.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def check_action(action: jax.Array, action_size: int, env_name: str) -> jax.Array:
    """Validates the shape of one unbatched action and returns it as float32.

    Args:
      action: [action_size] array.
      action_size: the env's action dimension.
      env_name: used in error messages.

    Returns:
      The action as a float32 array of shape [action_size] (values unchanged; NaN/inf
      pass through, see `wrappers.FiniteActionCheck`).

    Raises:
      ValueError: wrong shape (at trace time).
    """
    action = jnp.asarray(action, dtype=jnp.float32)
    if action.shape != (action_size,):
        raise ValueError(
            f"{env_name}: action has shape {action.shape}; expected ({action_size},). "
            "Batch with jax.vmap or brax's VmapWrapper."
        )
    return action
