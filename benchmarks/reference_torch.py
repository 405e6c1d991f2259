"""PyTorch reference planner for side-by-side CPU timings (not a test, not JAX).

A PyTorch implementation of the same planner the harness times in JAX (`planner_configs`):
Diffuser's temporal U-Net with Decision Diffuser's returns embedding, the cosine schedule,
ancestral sampling with inpainting of the current state, the N_f-step repair and RDM's
likelihood check. It follows the reference code's structure: channels-first Conv1d, one
network call per guidance pass (conditional, then unconditional), a Python loop over the
denoising steps. Run it with an interpreter that has torch and numpy (JAX is not needed):

  /path/to/torch/python benchmarks/reference_torch.py --config=rdm_locomotion --batch=1 \
      --json=results/benchmarks/cpu/<date>-<cpu>/reference_rdm_locomotion_b1.json

It writes rows in `bench_planner.py`'s schema with `impl: "torch"`, which `harness_tables`
puts in the reference column. `--parity_npz` instead loads a file written by
`reference_parity.py` (JAX parameters, inputs and outputs) and prints the largest |Δ|.
"""

from __future__ import annotations

import argparse
import json
import math
import platform

import numpy as np
import torch
from planner_configs import CONFIGS, median_after_warmup  # pure Python: no JAX import
from torch import nn


def cosine_betas(n_steps: int, s: float = 0.008) -> np.ndarray:
    """Diffuser's cosine schedule: [N] float64 betas, clipped to [0, 0.999]."""
    t = np.arange(n_steps + 1, dtype=np.float64) / n_steps
    f = np.cos((t + s) / (1 + s) * np.pi * 0.5) ** 2
    ac = f / f[0]
    return np.clip(1.0 - ac[1:] / ac[:-1], 0.0, 0.999)


class Schedule:
    """The coefficients sampling and the likelihood check read, as [N] float32 tensors."""

    def __init__(self, n_steps: int):
        betas = cosine_betas(n_steps)
        ac = np.cumprod(1.0 - betas)
        ac_prev = np.concatenate([[1.0], ac[:-1]])
        post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
        f32 = lambda a: torch.tensor(a, dtype=torch.float32)
        self.sqrt_ac = f32(np.sqrt(ac))
        self.sqrt_1m_ac = f32(np.sqrt(1.0 - ac))
        self.sqrt_recip_ac = f32(np.sqrt(1.0 / ac))
        self.sqrt_recipm1_ac = f32(np.sqrt(1.0 / ac - 1.0))
        self.post_var = f32(post_var)
        self.post_log_var = f32(np.log(np.maximum(post_var, 1e-20)))
        self.coef1 = f32(betas * np.sqrt(ac_prev) / (1.0 - ac))
        self.coef2 = f32((1.0 - ac_prev) * np.sqrt(1.0 - betas) / (1.0 - ac))


def _gather(coef: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """coef[t] for t [B], shaped [B, 1, 1] to broadcast over [B, H, D]."""
    return coef[t].reshape(-1, 1, 1)


def sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Diffuser's sinusoidal step embedding: [B] steps -> [B, dim] (sin half, cos half)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d (K, 'same') -> GroupNorm(8) -> Mish on [B, C, L]."""

    def __init__(self, c_in: int, c_out: int, k: int = 5):
        super().__init__()
        self.Conv1d_0 = nn.Conv1d(c_in, c_out, k, padding=k // 2)
        self.GroupNorm_0 = nn.GroupNorm(8, c_out)

    def forward(self, x):
        return nn.functional.mish(self.GroupNorm_0(self.Conv1d_0(x)))


class ResidualTemporalBlock(nn.Module):
    """Two Conv1dBlocks with Linear(Mish(emb)) added between them; 1x1 residual if C changes."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, k: int = 5):
        super().__init__()
        self.Conv1dBlock_0 = Conv1dBlock(c_in, c_out, k)
        self.Dense_0 = nn.Linear(emb_dim, c_out)
        self.Conv1dBlock_1 = Conv1dBlock(c_out, c_out, k)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, emb):
        h = self.Conv1dBlock_0(x) + self.Dense_0(nn.functional.mish(emb))[:, :, None]
        return self.Conv1dBlock_1(h) + self.residual(x)


class TemporalUnet(nn.Module):
    """The U-Net of `rdm_jax.networks.TemporalUnet`, channels-first, same parameter names.

    forward(x [B, H, D], t [B] int, cond [B, 1] | None, mask [B] | None) -> [B, H, D].
    """

    def __init__(self, transition_dim: int, dim: int, dim_mults, cond_dim: int, k: int = 5):
        super().__init__()
        self.dim, self.cond_dim = dim, cond_dim
        self.time_0, self.time_1 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)
        emb_dim = dim
        if cond_dim:
            self.cond_0, self.cond_1 = nn.Linear(cond_dim, dim), nn.Linear(dim, 4 * dim)
            self.cond_2 = nn.Linear(4 * dim, dim)
            emb_dim = 2 * dim
        chans = [dim * m for m in dim_mults]
        self.n_levels = len(chans)
        prev = transition_dim
        for i, ch in enumerate(chans):
            setattr(self, f"down_{i}_0", ResidualTemporalBlock(prev, ch, emb_dim, k))
            setattr(self, f"down_{i}_1", ResidualTemporalBlock(ch, ch, emb_dim, k))
            if i < len(chans) - 1:
                setattr(self, f"down_{i}_pool", nn.Conv1d(ch, ch, 3, 2, 1))
            prev = ch
        self.mid_0 = ResidualTemporalBlock(chans[-1], chans[-1], emb_dim, k)
        self.mid_1 = ResidualTemporalBlock(chans[-1], chans[-1], emb_dim, k)
        for i in range(len(chans) - 1, 0, -1):
            setattr(
                self, f"up_{i}_0", ResidualTemporalBlock(2 * chans[i], chans[i - 1], emb_dim, k)
            )
            setattr(
                self, f"up_{i}_1", ResidualTemporalBlock(chans[i - 1], chans[i - 1], emb_dim, k)
            )
            setattr(self, f"up_{i}_up", nn.ConvTranspose1d(chans[i - 1], chans[i - 1], 4, 2, 1))
        self.final_block = Conv1dBlock(dim, dim, k)
        self.final_conv = nn.Conv1d(dim, transition_dim, 1)

    def embedding(self, t, cond, mask):
        """Sinusoidal time embedding -> MLP, with the masked returns MLP: [B, emb_dim]."""
        emb = self.time_1(nn.functional.mish(self.time_0(sinusoidal(t, self.dim))))
        if self.cond_dim:
            if cond is None:
                cond = torch.zeros(t.shape[0], self.cond_dim)
                mask = torch.zeros(t.shape[0])
            c = nn.functional.mish(self.cond_0(cond))
            c = self.cond_2(nn.functional.mish(self.cond_1(c)))
            if mask is not None:
                c = c * mask[:, None]
            emb = torch.cat([emb, c], dim=-1)
        return emb

    def forward(self, x, t, cond=None, mask=None):
        emb = self.embedding(t, cond, mask)
        h, skips = x.transpose(1, 2), []  # [B, D, H]
        for i in range(self.n_levels):
            h = getattr(self, f"down_{i}_0")(h, emb)
            h = getattr(self, f"down_{i}_1")(h, emb)
            skips.append(h)
            if i < self.n_levels - 1:
                h = getattr(self, f"down_{i}_pool")(h)
        h = self.mid_1(self.mid_0(h, emb), emb)
        for i in range(self.n_levels - 1, 0, -1):
            h = torch.cat([h, skips[i]], dim=1)
            h = getattr(self, f"up_{i}_1")(getattr(self, f"up_{i}_0")(h, emb), emb)
            h = getattr(self, f"up_{i}_up")(h)
        return self.final_conv(self.final_block(h)).transpose(1, 2)


def load_jax_params(net: TemporalUnet, flat: dict[str, np.ndarray]) -> None:
    """Copies flattened flax parameters ('a/b/kernel' -> array) into `net` in place.

    Conv kernels [K, C, O] become torch Conv1d weights [O, C, K]; transposed-conv kernels
    [K, C, O] become ConvTranspose1d weights [C, O, K]; Dense kernels [I, O] become Linear
    weights [O, I]; GroupNorm scale becomes weight. Raises KeyError on a missing name.
    """
    with torch.no_grad():
        for path, value in flat.items():
            *mods, leaf = path.split("/")
            mod = net
            for m in mods:
                mod = getattr(mod, m)
            a = torch.tensor(np.asarray(value, np.float32))
            if leaf == "kernel":
                if isinstance(mod, nn.ConvTranspose1d):
                    a = a.permute(1, 2, 0)
                elif isinstance(mod, nn.Conv1d):
                    a = a.permute(2, 1, 0)
                else:
                    a = a.T
                target = mod.weight
            elif leaf == "scale":
                target = mod.weight
            else:
                target = getattr(mod, leaf)
            if tuple(target.shape) != tuple(a.shape):
                raise ValueError(f"{path}: shape {tuple(a.shape)} vs torch {tuple(target.shape)}.")
            target.copy_(a)


class Planner:
    """Sampling, repair and the likelihood check of one configuration, the reference way."""

    def __init__(self, spec: dict):
        m = spec["model"]
        if m.get("matmul_dtype", "float32") != "float32":
            raise ValueError(
                f"The reference runs in float32; matmul_dtype {m['matmul_dtype']!r} variants "
                f"are compared with the reference of {spec.get('reference')!r}."
            )
        self.obs_dim = m["obs_dim"]
        self.act_dim = m["act_dim"] if m.get("include_actions", True) else 0
        self.horizon, self.n_steps = m["horizon"], m["n_diffusion_steps"]
        self.transition_dim = self.obs_dim + self.act_dim
        self.predict_epsilon = m.get("predict_epsilon", True)
        self.cond_dim = 1 if m.get("condition") == "returns" else 0
        self.w = spec["guidance_w"] if self.cond_dim else None
        self.repair_steps = spec["repair_steps"]
        self.net = TemporalUnet(self.transition_dim, m["dim"], m["dim_mults"], self.cond_dim)
        self.net.eval()
        self.sched = Schedule(self.n_steps)

    @property
    def passes(self) -> int:
        """Network calls per denoising step (2 with classifier-free guidance)."""
        return 2 if self.w is not None else 1

    def x0_hat(self, x, t, cond):
        """The model's τ⁰ from τ^t: guided as out_u + w (out_c − out_u), two calls."""
        if self.w is not None:
            ones = torch.ones(x.shape[0])
            out_c = self.net(x, t, cond, ones)
            out_u = self.net(x, t, None, None)
            out = out_u + self.w * (out_c - out_u)
        else:
            out = self.net(x, t)
        if self.predict_epsilon:
            s = self.sched
            out = _gather(s.sqrt_recip_ac, t) * x - _gather(s.sqrt_recipm1_ac, t) * out
        return out.clamp(-1.0, 1.0)

    def denoise(self, x, n: int, cond, start, temperature: float = 0.5):
        """n ancestral steps from τ^n with the current state inpainted at position 0."""
        s, b = self.sched, x.shape[0]
        x[:, 0, self.act_dim :] = start
        for ti in range(n - 1, -1, -1):
            t = torch.full((b,), ti, dtype=torch.long)
            x0 = self.x0_hat(x, t, cond)
            mean = _gather(s.coef1, t) * x0 + _gather(s.coef2, t) * x
            if ti > 0:
                x = mean + temperature * torch.exp(
                    0.5 * _gather(s.post_log_var, t)
                ) * torch.randn_like(x)
            else:
                x = mean
            x[:, 0, self.act_dim :] = start
        return x

    def plan(self, b: int, cond, start):
        """A plan from scratch: N steps from N(0, 0.5² I)."""
        x = 0.5 * torch.randn(b, self.horizon, self.transition_dim)
        return self.denoise(x, self.n_steps, cond, start)

    def repair(self, x0, cond, start):
        """RDM's repair: τ⁰ re-noised to step N_f, then N_f steps."""
        n, s = self.repair_steps, self.sched
        t = torch.full((x0.shape[0],), n - 1, dtype=torch.long)
        x = _gather(s.sqrt_ac, t) * x0 + _gather(s.sqrt_1m_ac, t) * torch.randn_like(x0)
        return self.denoise(x, n, cond, start)

    def likelihood(self, x0, cond, steps=(5, 10, 15)):
        """RDM's plan KL at steps I: all levels and guidance passes in ONE network call.

        Returns [B] mean KL over the levels (nats per element).
        """
        s, b, k = self.sched, x0.shape[0], len(steps)
        t = torch.cat([torch.full((b,), i - 1, dtype=torch.long) for i in steps])
        xk = x0.repeat(k, 1, 1)
        xt = _gather(s.sqrt_ac, t) * xk + _gather(s.sqrt_1m_ac, t) * torch.randn_like(xk)
        if self.w is not None:  # cond and uncond rows stacked: the same rows as the JAX check
            r = k * b
            ck = cond.repeat(k, 1)
            mask = torch.cat([torch.ones(r), torch.zeros(r)])
            out = self.net(xt.repeat(2, 1, 1), t.repeat(2), ck.repeat(2, 1), mask)
            out = out[r:] + self.w * (out[:r] - out[r:])
        else:
            out = self.net(xt, t)
        if self.predict_epsilon:
            out = _gather(s.sqrt_recip_ac, t) * xt - _gather(s.sqrt_recipm1_ac, t) * out
        x0_hat = out.clamp(-1.0, 1.0)
        diff = _gather(s.coef1, t) * (xk - x0_hat)
        kl = (diff**2 / (2.0 * _gather(s.post_var, t).clamp_min(1e-20))).mean(dim=(1, 2))
        return kl.reshape(k, b).mean(0)


def bench(config: str, b: int, repeats: int, measure: list[str], skip_plan_above: int) -> dict:
    """One row of `bench_planner.py`'s schema (times in its units) for the torch planner."""
    spec = CONFIGS[config]
    pl = Planner(spec)
    torch.manual_seed(0)
    x = torch.randn(b, pl.horizon, pl.transition_dim)
    t = torch.full((b,), 10, dtype=torch.long)
    cond = torch.ones(b, 1) if pl.cond_dim else None
    start = torch.zeros(b, pl.obs_dim)
    row = dict(config=config, batch=b, impl="torch", torch=torch.__version__)
    row["threads"] = torch.get_num_threads()
    with torch.inference_mode():
        if "forward" in measure:
            mask = None if cond is None else torch.ones(b)
            m = median_after_warmup(lambda: pl.net(x, t, cond, mask), repeats)
            row.update(ms_per_forward=1e3 * m)
            m = median_after_warmup(lambda: pl.x0_hat(x, t, cond), repeats)
            row.update(step_ms=1e3 * m)
        if "kl" in measure:
            m = median_after_warmup(lambda: pl.likelihood(x.clamp(-1, 1), cond), repeats)
            row.update(kl_ms=1e3 * m, kl_rows=3 * b * pl.passes)
        if "repair" in measure:
            m = median_after_warmup(lambda: pl.repair(x.clamp(-1, 1), cond, start), repeats)
            row.update(repair_steps=pl.repair_steps, repair_s=m)
        if "plan" in measure and b <= skip_plan_above:
            m = median_after_warmup(lambda: pl.plan(b, cond, start), max(1, min(repeats, 3)))
            row.update(plan_steps=pl.n_steps, plan_s=m)
    row["params"] = sum(p.numel() for p in pl.net.parameters())
    return row


def parity(path: str) -> float:
    """Largest |torch − JAX| over the outputs stored in `path` (see reference_parity.py)."""
    data = dict(np.load(path, allow_pickle=False))
    config = str(data.pop("config"))
    pl = Planner(CONFIGS[config])
    load_jax_params(pl.net, {k[6:]: v for k, v in data.items() if k.startswith("param:")})
    cond = torch.tensor(data["cond"]) if "cond" in data else None
    mask = torch.tensor(data["mask"]) if "mask" in data else None
    with torch.inference_mode():
        out = pl.net(torch.tensor(data["x"]), torch.tensor(data["t"]).long(), cond, mask)
    return float(np.max(np.abs(out.numpy() - data["out"])))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="rdm_locomotion", choices=sorted(CONFIGS))
    p.add_argument("--batch", default="1,64", help="Comma-separated batch sizes.")
    p.add_argument("--repeats", type=int, default=5, help="Timed runs per measurement.")
    p.add_argument("--measure", action="append", choices=["forward", "kl", "repair", "plan"])
    p.add_argument("--skip_plan_above", type=int, default=1, help="No full plans above this B.")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads.")
    p.add_argument("--json", default=None, help="Write the rows here.")
    p.add_argument("--parity_npz", default=None, help="Only check parity against this file.")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.parity_npz:
        print(json.dumps(dict(max_abs_diff=parity(a.parity_npz))))
        return
    measure = a.measure or ["forward", "kl", "repair", "plan"]
    rows = []
    for b in (int(v) for v in a.batch.split(",")):
        rows.append(bench(a.config, b, a.repeats, measure, a.skip_plan_above))
        print(json.dumps(rows[-1]), flush=True)
    env = dict(
        torch=torch.__version__,
        numpy=np.__version__,
        python=platform.python_version(),
        threads=torch.get_num_threads(),
        mkldnn=torch.backends.mkldnn.is_available(),
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(env=env, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
