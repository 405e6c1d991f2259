"""Whole RDM episodes timed the way the PyTorch reference code evaluates them (not a test).

An eager PyTorch port of a trained planner (the `TrajectoryMLP` denoiser and the
inverse-dynamics MLP, with the checkpoint's weights and CDF normalizers) driving
gymnasium's MuJoCo Hopper in the reference code's structure: a Python loop per env step
that normalizes the observation, computes RDM's likelihood at the setting's levels I,
decides keep / future-context repair / plan from scratch with the setting's thresholds,
denoises with one network call per guidance pass (conditional, then unconditional) and
per step, runs the inverse dynamics and steps the env, with ε-random actions; episodes one
after another. The rule is `rdm_jax.planner`'s with `rdm_jax.replan.decide` for the RDM
method (periodic scratch after H − 1 steps, a scratch plan when exhausted), re-implemented
here line for line.

It needs an interpreter with torch, numpy, gymnasium and mujoco (JAX is not needed); the
weights come from `reference_loop_dump.py` (JAX side):

  python benchmarks/reference_loop_dump.py --out=/tmp/hopper_me.npz
  taskset -c 1 /path/to/torch/python benchmarks/reference_loop.py --weights=/tmp/hopper_me.npz \
      --setting=results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282 \
      --episodes=1 --steps=200 --json=reference_b1.json

Before timing it checks one denoiser forward and one inverse-dynamics forward (and the
normalizers) against the JAX outputs stored in the .npz and prints the largest |Δ|.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from planner_configs import recorded_setting  # pure Python: no JAX import
from reference_torch import Schedule, _gather, load_jax_params, sinusoidal  # no JAX import
from torch import nn

KEEP, FUTURE, SCRATCH = 0, 1, 2  # rdm_jax.replan.Decision's values
DECISIONS = ("keep", "future", "scratch")
# The setting fields this loop implements, with the only values it supports for the rest.
SUPPORTED = dict(
    method=("rdm",),
    kl_context=("observed_prefix",),
    repair_depth=("paper",),
    kl_guidance=(True,),
    repair_gap=(0,),
    escalate_within=(0,),
    initial_temperature=(None,),
    replan_when_exhausted=(True,),
    periodic_scratch=(None, True),
)


class TrajectoryMLP(nn.Module):
    """`rdm_jax.networks.TrajectoryMLP` with the same parameter names (Linear for Dense).

    forward(x [B, H, D], t [B] int, cond [B, C] | None, mask [B] | None) -> [B, H, D].
    """

    def __init__(self, horizon: int, transition_dim: int, dim: int, width: int, depth: int):
        super().__init__()
        self.dim, self.depth = dim, depth
        self.time_0, self.time_1 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)
        self.cond_0, self.cond_1 = nn.Linear(1, dim), nn.Linear(dim, 4 * dim)
        self.cond_2 = nn.Linear(4 * dim, dim)
        emb = 2 * dim
        setattr(self, "in", nn.Linear(horizon * transition_dim + emb, width))
        for i in range(depth):  # flax LayerNorm: epsilon 1e-6
            setattr(self, f"block_{i}_norm", nn.LayerNorm(width, eps=1e-6))
            setattr(self, f"block_{i}_emb", nn.Linear(emb, width))
            setattr(self, f"block_{i}_0", nn.Linear(width, width))
            setattr(self, f"block_{i}_1", nn.Linear(width, width))
        self.out_norm = nn.LayerNorm(width, eps=1e-6)
        self.out = nn.Linear(width, horizon * transition_dim)

    def embedding(self, t, cond, mask):
        """Sinusoidal time embedding -> MLP ⊕ the masked returns MLP: [B, 2·dim]."""
        emb = self.time_1(nn.functional.mish(self.time_0(sinusoidal(t, self.dim))))
        if cond is None:  # the unconditional pass: the condition dropped
            c = torch.zeros(t.shape[0], self.dim)
        else:
            c = nn.functional.mish(self.cond_0(cond))
            c = self.cond_2(nn.functional.mish(self.cond_1(c)))
            if mask is not None:
                c = c * mask[:, None]
        return torch.cat([emb, c], dim=-1)

    def forward(self, x, t, cond=None, mask=None):
        emb = self.embedding(t, cond, mask)
        m = nn.functional.mish(emb)
        h = getattr(self, "in")(torch.cat([x.reshape(x.shape[0], -1), emb], dim=-1))
        for i in range(self.depth):
            z = getattr(self, f"block_{i}_norm")(h) + getattr(self, f"block_{i}_emb")(m)
            z = nn.functional.mish(getattr(self, f"block_{i}_0")(z))
            h = h + getattr(self, f"block_{i}_1")(z)
        return self.out(self.out_norm(h)).reshape(x.shape)


class InverseDynamics(nn.Module):
    """`rdm_jax.networks.InverseDynamics`: MLP(s_t ⊕ s_next) with ReLU -> a (normalized)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int = 2):
        super().__init__()
        self.layers = layers
        for i in range(layers):
            setattr(self, f"hidden_{i}", nn.Linear(2 * obs_dim if i == 0 else hidden, hidden))
        self.out = nn.Linear(hidden, act_dim)

    def forward(self, s, s_next):
        h = torch.cat([s, s_next], dim=-1)
        for i in range(self.layers):
            h = torch.relu(getattr(self, f"hidden_{i}")(h))
        return self.out(h)


class CDFNormalizer:
    """`rdm_jax.data.normalizers.CDFNormalizer` in NumPy: x -> 2 F(x) − 1 per dim."""

    def __init__(self, quantiles: np.ndarray):
        self.q = np.asarray(quantiles, np.float32)  # [K, D]
        self.probs = np.linspace(0.0, 1.0, self.q.shape[0], dtype=np.float32)

    def _side(self, q: np.ndarray, x: np.ndarray, side: str) -> np.ndarray:
        num = q.shape[0]
        i = np.searchsorted(q, x, side=side)
        k = np.clip(i - 1, 0, num - 2)
        lo, hi = q[k], q[k + 1]
        t = np.clip((x - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0, 1.0)
        cdf = self.probs[k] + t * (self.probs[k + 1] - self.probs[k])
        return np.where(i == 0, 0.0, np.where(i == num, 1.0, cdf))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """[..., D] -> [..., D] float32 in [-1, 1]."""
        x = np.asarray(x, np.float32)
        flat = x.reshape(-1, x.shape[-1])
        out = np.empty_like(flat)
        for d in range(flat.shape[1]):
            q, col = self.q[:, d], flat[:, d]
            out[:, d] = 0.5 * (self._side(q, col, "left") + self._side(q, col, "right"))
        return (2.0 * out - 1.0).reshape(x.shape).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        """[..., D] -> [..., D]; inputs clipped to [-1, 1] first."""
        p = np.clip((np.asarray(x, np.float32) + 1.0) / 2.0, 0.0, 1.0)
        flat = p.reshape(-1, p.shape[-1])
        out = np.stack(
            [np.interp(flat[:, d], self.probs, self.q[:, d]) for d in range(flat.shape[1])], -1
        )
        return out.reshape(p.shape).astype(np.float32)


def load_setting(spec: str) -> dict:
    """The setting NAME of a sweep's meta.json (`META:NAME`), checked against `SUPPORTED`."""
    setting = recorded_setting(spec)
    for field, allowed in SUPPORTED.items():
        value = setting.get(field, allowed[0])
        if value not in allowed:
            raise ValueError(f"{field}={value!r} in {spec}; this loop implements {allowed}.")
    return setting


class ReferenceRDM:
    """RDM's per-step rule for one episode, written the reference way (batch 1, eager).

    Mirrors `rdm_jax.planner.make_planner(...).step` for the RDM method: the plan [H, D]
    lives in normalized space with the observed states written at the executed positions.
    """

    def __init__(self, weights: dict, setting: dict):
        mc = json.loads(str(weights["model_config"]))
        self.h, self.d = mc["horizon"], mc["obs_dim"]
        self.n_steps = mc["n_diffusion_steps"]
        if mc["predict_epsilon"] or not mc["clip_denoised"] or mc["condition"] != "returns":
            raise ValueError(f"Model config {mc} is not the x0-predicting returns planner.")
        self.net = TrajectoryMLP(self.h, self.d, mc["dim"], mc["mlp_width"], mc["mlp_depth"])
        self.inv = InverseDynamics(self.d, mc["act_dim"], mc["inv_hidden_dim"])
        for prefix, module in (("den:", self.net), ("inv:", self.inv)):
            flat = {k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)}
            load_jax_params(module, flat)
            module.eval()
        self.obs_norm = CDFNormalizer(weights["obs_quantiles"])
        self.act_norm = CDFNormalizer(weights["act_quantiles"])
        self.sched = Schedule(self.n_steps)
        self.s = setting
        self.w = float(setting["guidance_w"])
        self.cond = torch.full((1, 1), float(setting["target_return"]))
        self.ones = torch.ones(1)
        self.calls = 0  # network calls of the denoiser (batch 1: = per-sample forwards)

    def reset(self, seed: int) -> None:
        """A new episode: no plan; noise from a generator seeded with `seed`."""
        self.gen = torch.Generator().manual_seed(seed)
        self.plan = torch.zeros(self.h, self.d)  # [H, D]
        self.index, self.has_plan = 0, False
        self.since_scratch = self.since_replan = 0

    def randn(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, generator=self.gen)

    def x0_hat(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Guided τ⁰ estimate: out_u + w (out_c − out_u), one network call per pass."""
        out_c = self.net(x, t, self.cond, self.ones)
        out_u = self.net(x, t, None, None)
        self.calls += 2
        return (out_u + self.w * (out_c - out_u)).clamp(-1.0, 1.0)

    def likelihood(self, plan: torch.Tensor) -> float:
        """L_t: mean over the levels I of the KL of the plan, position 0 inpainted."""
        s, x0 = self.sched, plan[None]  # [1, H, D]
        kls = []
        for step in self.s["kl_steps"]:
            t = torch.full((1,), step - 1, dtype=torch.long)
            xt = _gather(s.sqrt_ac, t) * x0 + _gather(s.sqrt_1m_ac, t) * self.randn(
                1, self.h, self.d
            )
            xt[:, 0] = x0[:, 0]
            diff = _gather(s.coef1, t) * (x0 - self.x0_hat(xt, t))
            kl = diff**2 / (2.0 * _gather(s.post_var, t).clamp_min(1e-20))
            kls.append(float(kl[:, 1:].sum() / ((self.h - 1) * self.d)))  # position 0 left out
        return sum(kls) / len(kls)

    def denoise(self, x: torch.Tensor, n: int, start: torch.Tensor) -> torch.Tensor:
        """n ancestral steps (network indices n − 1 … 0), the current state at position 0."""
        s, temp = self.sched, float(self.s["temperature"])
        x[:, 0] = start
        for ti in range(n - 1, -1, -1):
            t = torch.full((1,), ti, dtype=torch.long)
            mean = _gather(s.coef1, t) * self.x0_hat(x, t) + _gather(s.coef2, t) * x
            if ti > 0:
                noise = self.randn(1, self.h, self.d)
                x = mean + temp * torch.exp(0.5 * _gather(s.post_log_var, t)) * noise
            else:
                x = mean
            x[:, 0] = start
        return x

    def step(self, obs: np.ndarray) -> tuple[np.ndarray, int, bool]:
        """(action [A], decision, whether the likelihood was computed) for one observation."""
        s = torch.from_numpy(self.obs_norm.normalize(obs))  # [obs_dim]
        plan = self.plan.clone()
        plan[self.index] = s
        exhausted = self.index >= self.h - 1
        periodic = self.s.get("periodic_scratch") is not False and self.since_scratch >= self.h - 1
        check = self.has_plan and not exhausted and not periodic
        decision = SCRATCH
        if check:
            kl = self.likelihood(plan)
            if kl > self.s["scratch_threshold"]:
                decision = SCRATCH
            elif kl > self.s["future_threshold"]:
                decision = FUTURE
            else:
                decision = KEEP
        index = self.index
        if decision == SCRATCH:
            x = float(self.s["temperature"]) * self.randn(1, self.h, self.d)
            plan, index = self.denoise(x, int(self.s["n_scratch"]), s)[0], 0
        elif decision == FUTURE:
            src = torch.clamp(torch.arange(self.h) + self.index, max=self.h - 1)
            x0 = plan[src][None]  # executed states dropped, the last state repeated
            x0[:, 0] = s
            n, t = int(self.s["n_future"]), torch.full((1,), int(self.s["n_future"]) - 1)
            noise = float(self.s["renoise_scale"]) * self.randn(1, self.h, self.d)
            x = _gather(self.sched.sqrt_ac, t) * x0 + _gather(self.sched.sqrt_1m_ac, t) * noise
            plan, index = self.denoise(x, n, s)[0], 0
        nxt = min(index + 1, self.h - 1)
        a = self.inv(plan[index][None], plan[nxt][None])[0]
        self.plan, self.index, self.has_plan = plan, nxt, True
        self.since_scratch = (0 if decision == SCRATCH else self.since_scratch) + 1
        self.since_replan = (0 if decision != KEEP else self.since_replan) + 1
        return self.act_norm.unnormalize(a.numpy()), decision, check


def run_episode(planner: ReferenceRDM, env, seed: int, steps: int, epsilon: float) -> dict:
    """One episode of at most `steps` env steps (ends on a fall); its counts and return."""
    rng = np.random.default_rng(seed)
    planner.reset(seed)
    obs, _ = env.reset(seed=seed)
    counts, checks, ret, calls0 = [0, 0, 0], 0, 0.0, planner.calls
    t = 0
    while t < steps:
        t += 1
        action, decision, check = planner.step(obs)
        counts[decision] += 1
        checks += int(check)
        if rng.random() < epsilon:  # ε-random action, uniform in [-1, 1]^A
            action = rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        ret += float(reward)
        if terminated or truncated:
            break
    return dict(steps=t, counts=counts, kl_checks=checks, calls=planner.calls - calls0, ret=ret)


def run(planner: ReferenceRDM, env, episodes: int, steps: int, epsilon: float, seed: int):
    """`episodes` episodes one after another (seeds seed, seed + 1, ...): one timed row."""
    t0, c0 = time.perf_counter(), time.process_time()
    eps = [run_episode(planner, env, seed + i, steps, epsilon) for i in range(episodes)]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = sum(e["steps"] for e in eps)
    counts = np.sum([e["counts"] for e in eps], axis=0).tolist()
    calls = sum(e["calls"] for e in eps)
    return dict(
        impl="torch_reference_loop",
        episodes=episodes,
        steps=steps,
        wall_s=wall,
        cpu_s=cpu,  # process CPU time; below wall_s the core was shared
        cpu_over_wall=cpu / wall,
        env_steps=n,
        env_steps_per_s=n / wall,
        decisions=n,  # one replanning decision per env step
        decisions_per_s=n / wall,
        decision_counts=dict(zip(DECISIONS, counts, strict=True)),
        kl_checks=sum(e["kl_checks"] for e in eps),
        network_calls=calls,
        forwards=calls,  # batch 1: one per-sample forward per call
        forwards_per_decision=calls / n,
        ms_per_forward=1e3 * wall / max(calls, 1),
        episode_steps=[e["steps"] for e in eps],
        mean_return=statistics.fmean(e["ret"] for e in eps),
    )


def parity(planner: ReferenceRDM, weights: dict) -> dict:
    """Largest |torch − JAX| of one denoiser forward, one inverse-dynamics forward and the
    two normalizers on the inputs stored by `reference_loop_dump.py`."""
    w = {k: torch.tensor(v) for k, v in weights.items() if k.startswith("parity_")}
    with torch.inference_mode():
        den = planner.net(w["parity_x"], w["parity_t"].long(), w["parity_cond"], w["parity_mask"])
        inv = planner.inv(w["parity_s"], w["parity_s_next"])
    err = lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
    return dict(
        denoiser=err(den.numpy(), weights["parity_den_out"]),
        inverse_dynamics=err(inv.numpy(), weights["parity_inv_out"]),
        obs_normalize=err(
            planner.obs_norm.normalize(weights["parity_obs"]), weights["parity_obs_normalized"]
        ),
        act_unnormalize=err(
            planner.act_norm.unnormalize(weights["parity_act"]),
            weights["parity_act_unnormalized"],
        ),
        denoiser_out_max=float(np.abs(weights["parity_den_out"]).max()),
        inverse_dynamics_out_max=float(np.abs(weights["parity_inv_out"]).max()),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, help="The .npz of reference_loop_dump.py.")
    p.add_argument("--setting", required=True, help="META_JSON:NAME, a sweep's setting.")
    p.add_argument("--env", default="Hopper-v4", help="gymnasium env id (v4 or v5).")
    p.add_argument("--episodes", type=int, default=1, help="Episodes, one after another.")
    p.add_argument("--steps", type=int, default=200, help="Env steps per episode (at most).")
    p.add_argument("--epsilon", type=float, default=0.03, help="Random-action probability.")
    p.add_argument("--seed", type=int, default=0, help="Episode i uses seed + i.")
    p.add_argument("--warmup", type=int, default=1, help="Untimed episodes first (seed −1…).")
    p.add_argument("--repeats", type=int, default=1, help="Timed runs (each a row).")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads.")
    p.add_argument("--json", default=None, help="Write the rows here.")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    weights = dict(np.load(a.weights, allow_pickle=False))
    setting = load_setting(a.setting)
    planner = ReferenceRDM(weights, setting)
    errors = parity(planner, weights)
    print(json.dumps(dict(parity_max_abs_diff=errors)), flush=True)
    env = gym.make(a.env)
    rows = []
    with torch.inference_mode():
        for i in range(a.warmup):
            run_episode(planner, env, 10_000 + i, a.steps, a.epsilon)
        for _ in range(a.repeats):
            row = run(planner, env, a.episodes, a.steps, a.epsilon, a.seed)
            row.update(env=a.env, epsilon=a.epsilon, setting=a.setting, threads=a.threads)
            rows.append(row)
            print(json.dumps(row), flush=True)
    info = dict(
        torch=torch.__version__,
        numpy=np.__version__,
        gymnasium=gym.__version__,
        python=platform.python_version(),
        threads=torch.get_num_threads(),
        checkpoint=str(weights["checkpoint"]),
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(env=info, setting=setting, parity=errors, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
