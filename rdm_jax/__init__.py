"""rdm_jax: Adaptive Online Replanning with Diffusion Models, in JAX/Flax.

The public API is pure functions over explicit pytrees; see README.md.
"""

__version__ = "0.1.0"

from rdm_jax import _quiet

_quiet.install()
