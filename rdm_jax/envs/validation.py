"""Input checks shared by every environment.

Shape errors are raised at trace time (`ValueError`). A NaN/inf action can only be seen
at run time: eagerly it raises `ValueError`; under `jit` a host callback raises, and the
runtime error carries the same message.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _raise_if_not_finite(ok: np.ndarray, env_name: str) -> None:
    if not bool(np.all(ok)):
        raise ValueError(
            f"{env_name}: action contains NaN or inf; expected finite values in [-1, 1]."
        )


def check_action(
    action: jax.Array, action_size: int, env_name: str, check_finite: bool = True
) -> jax.Array:
    """Validates one unbatched action and returns it as float32.

    Args:
      action: [action_size] array.
      action_size: the env's action dimension.
      env_name: used in error messages.
      check_finite: also check for NaN/inf. Under `jit` this costs one host callback per
        step (a device sync on GPU); fast rollouts may turn it off.

    Returns:
      The action as a float32 array of shape [action_size].

    Raises:
      ValueError: wrong shape (at trace time) or a non-finite entry (at run time).
    """
    action = jnp.asarray(action, dtype=jnp.float32)
    if action.shape != (action_size,):
        raise ValueError(
            f"{env_name}: action has shape {action.shape}; expected ({action_size},). "
            "Batch with jax.vmap or brax's VmapWrapper."
        )
    if not check_finite:
        return action
    finite = jnp.all(jnp.isfinite(action))
    if isinstance(finite, jax.core.Tracer):
        jax.debug.callback(_raise_if_not_finite, finite, env_name)
    else:
        _raise_if_not_finite(np.asarray(finite), env_name)
    return action
