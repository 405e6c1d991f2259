"""Why does a locomotion planner fail? Two checks against its training data (not a test).

1. Inverse dynamics: actions predicted from dataset pairs (s_t, s_t+1) vs the dataset's.
2. Plan smoothness: mean |s_t+1 − s_t| (normalized space) of fresh plans from dataset
   states vs the same of dataset windows. A well-trained planner's plans move like the data.

  python scripts/plan_check.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \\
      --dataset=/work/data/hopper-medium-expert.hdf5
"""

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from experiments import quiet_logs
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import sampling
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import load_d4rl

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Planner checkpoint or export.")
_DATASET = flags.DEFINE_string("dataset", None, "The D4RL-layout HDF5 it was trained on.")
_PLANS = flags.DEFINE_integer("plans", 16, "Fresh plans (from random dataset states).")
_TARGET = flags.DEFINE_float("target_return", 0.9, "Returns condition of the plans.")
_TEMPERATURE = flags.DEFINE_float("temperature", 0.5, "Sampling noise scale of the plans.")
_W = flags.DEFINE_float("guidance_w", 1.2, "Classifier-free guidance weight of the plans.")


def main(argv):
    del argv
    quiet_logs.quiet_library_logs()
    loaded = ckpt.load_checkpoint(_CHECKPOINT.value)
    mc = loaded.config
    planner = model_lib.build_model(mc)
    data = load_d4rl(_DATASET.value, obs_dim=mc.obs_dim, act_dim=mc.act_dim)
    on, an = loaded.normalizers["observations"], loaded.normalizers["actions"]
    rng = np.random.default_rng(0)
    ends = data.terminals | data.timeouts
    pairs = rng.choice(np.nonzero(~ends[:-1])[0], 20000)
    s, s2, a = (
        jnp.asarray(x)
        for x in (data.observations[pairs], data.observations[pairs + 1], data.actions[pairs])
    )
    pred = an.unnormalize(
        planner.inv_apply(loaded.params.inverse_dynamics, on.normalize(s), on.normalize(s2))
    )
    corr = [
        float(np.corrcoef(np.asarray(pred)[:, i], np.asarray(a)[:, i])[0, 1])
        for i in range(mc.act_dim)
    ]
    print(
        f"inverse dynamics: action MSE {float(jnp.mean((pred - a) ** 2)):.4f} "
        f"(action variance {float(jnp.mean(jnp.var(a, 0))):.4f}); correlation per dim "
        + " ".join(f"{c:.3f}" for c in corr)
    )
    b, h = _PLANS.value, mc.horizon
    starts = rng.choice(len(data.observations) - h, b)
    s0 = on.normalize(jnp.asarray(data.observations[starts]))
    inpaint = schedule_lib.inpaint_states(b, h, mc.transition_dim, {0: s0}, mc.obs_offset)
    plans = sampling.sample_from_scratch(
        planner.diffusion,
        loaded.params.denoiser,
        jax.random.PRNGKey(0),
        (b, h, mc.transition_dim),
        cond=jnp.full((b, 1), _TARGET.value),
        inpaint=inpaint,
        temperature=_TEMPERATURE.value,
        guidance_w=_W.value or None,
    )
    states = np.asarray(plans.x0)[..., mc.obs_offset : mc.obs_offset + mc.obs_dim]
    windows = np.stack(
        [np.asarray(on.normalize(jnp.asarray(data.observations[i : i + h]))) for i in starts]
    )
    print(
        f"plan smoothness: mean |Δs| per step {np.abs(np.diff(states, axis=1)).mean():.3f} "
        f"in plans vs {np.abs(np.diff(windows, axis=1)).mean():.3f} in dataset windows"
    )


if __name__ == "__main__":
    flags.mark_flags_as_required(["checkpoint", "dataset"])
    app.run(main)
