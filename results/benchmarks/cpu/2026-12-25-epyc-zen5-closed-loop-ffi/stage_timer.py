"""A hopper `mj_step` inside `mujoco.batch` with and without the bindings' stage timer (not a test).

MuJoCo's Python bindings set the global `mjcb_time` to a steady-clock function, and
`mj_step` reads it around every pipeline stage. This steps 16 hoppers 200 times (4 steps
each, changing controls) with the timer on and off, alternating six times, checks that the
states agree bit for bit, and writes the us per `mj_step` of each run.

  taskset -c 0 python results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-ffi/stage_timer.py OUT
"""

import json
import statistics
import sys
import time

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from rdm_jax.envs import locomotion, native

N, TICKS = 16, 200


def main():
    model = locomotion.LocomotionEnv("hopper").mj_model
    timer = native._DEFAULT_TIMER
    batch = mj_batch.Batch(model, nsim=N, nthread=1)
    batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
    start = model.qpos0 + np.random.default_rng(0).normal(0, 0.005, (N, model.nq))

    def run():
        states = []
        for i in range(TICKS):
            if i % 50 == 0:
                batch.bind("qpos")[:] = start
                batch.bind("qvel")[:] = 0
                batch.bind("qacc_warmstart")[:] = 0
            batch.bind("ctrl")[:] = 0.5 * np.sin(i + np.arange(N))[:, None]
            batch.step(nstep=locomotion.FRAME_SKIP)
            states.append(batch.bind("qpos").copy())
        return np.array(states)

    us = {"on": [], "off": []}
    same = True
    for _ in range(6):
        for mode in ("on", "off"):
            timer._slot.value = timer._default if mode == "on" else None
            t0 = time.perf_counter()
            states = run()
            us[mode].append((time.perf_counter() - t0) / (TICKS * N * locomotion.FRAME_SKIP) * 1e6)
            if mode == "on":
                ref = states
            else:
                same &= bool(np.array_equal(states, ref))
    result = dict(us_per_mj_step=us, median={k: statistics.median(v) for k, v in us.items()})
    result["states_equal"] = same
    print(json.dumps(result["median"]), "states equal:", same)
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
