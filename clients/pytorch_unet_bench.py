#!/usr/bin/env python3
"""PyTorch's time for the work `msfm bench unet` measures, on the same machine: the two U-Net
presets of shared docs/unet.md (clean FiLM on [time embedding, condition], 154,098 and
850,707 + 8,806 parameters), one training step (forward, backward, AdamW) at batch 256 and one
plan (20 RK4 steps, 80 evaluations, condition encoded once) at batch 1 and 50, medians after a
warm-up, at each thread count asked for.

The module paths are those of `msfm export`, so `--weights model.safetensors` (a Push-T or
Square export) loads strictly into the matching preset: a check that this is the same network,
not a timing input.

    bash clients/setup.sh pytorch
    clients/.venv/pytorch/bin/python clients/pytorch_unet_bench.py --threads 1 2 --json FILE
"""

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch
from torch import nn

PRESETS = {
    # channels, horizon, widths, kernel, groups, activation, blocks per level, middle blocks,
    # time width, raw condition, encoded condition (None: raw into FiLM)
    "pusht": dict(channels=2, horizon=8, widths=(16, 32, 64), kernel=5, groups=8, act=nn.ELU,
                  blocks=1, mid=1, time_dim=32, cond=6, cond_embed=None, params=154_098, encoder=0),
    "square": dict(channels=13, horizon=64, widths=(32, 60, 124), kernel=3, groups=4, act=nn.SiLU,
                   blocks=2, mid=2, time_dim=78, cond=118, cond_embed=74, params=850_707, encoder=8_806),
}
TRAIN_BATCH = 256
PLAN_BATCHES = (1, 50)
PLAN_STEPS = 20


class ConvNormAct(nn.Module):
    def __init__(self, c_in, c_out, kernel, groups, act):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, c_out)
        self.act = act()

    def forward(self, x):
        return self.act(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    """Conv-norm-act, FiLM `scale · h + shift` from act(g), conv-norm-act, plus the skip."""

    def __init__(self, c_in, c_out, film_in, kernel, groups, act):
        super().__init__()
        self.block1 = ConvNormAct(c_in, c_out, kernel, groups, act)
        self.film = nn.Linear(film_in, 2 * c_out)
        self.block2 = ConvNormAct(c_out, c_out, kernel, groups, act)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else None
        self.width = c_out

    def forward(self, x, g_act):
        scale, shift = self.film(g_act).unsqueeze(-1).split(self.width, dim=1)
        h = self.block2(scale * self.block1(x) + shift)
        return h + (x if self.skip is None else self.skip(x))


class TemporalUnet(nn.Module):
    def __init__(self, p):
        super().__init__()
        act, k, g, w = p["act"], p["kernel"], p["groups"], p["widths"]
        d = p["time_dim"]
        self.act = act()
        # Not persistent: an export holds parameters only.
        frequencies = torch.exp(-math.log(1e4) * torch.arange(d // 2) / (d // 2 - 1))
        self.register_buffer("frequencies", frequencies, persistent=False)
        self.time_mlp = nn.Sequential(nn.Linear(d, 2 * d), act(), nn.Linear(2 * d, d))
        self.cond_encoder = nn.Linear(p["cond"], p["cond_embed"]) if p["cond_embed"] else None
        film = d + (p["cond_embed"] or p["cond"])
        block = lambda c_in, c_out: ResBlock(c_in, c_out, film, k, g, act)
        self.down = nn.ModuleList()
        previous = p["channels"]
        for width in w:
            self.down.append(nn.ModuleList([block(previous if j == 0 else width, width) for j in range(p["blocks"])]))
            previous = width
        self.downsample = nn.ModuleList([nn.Conv1d(c, c, 3, stride=2, padding=1) for c in w[:-1]])
        self.mid = nn.ModuleList([block(w[-1], w[-1]) for _ in range(p["mid"])])
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for i in range(len(w) - 1, 0, -1):
            self.up.append(nn.ModuleList([block(2 * w[i] if j == 0 else w[i - 1], w[i - 1]) for j in range(p["blocks"])]))
            self.upsample.append(nn.ConvTranspose1d(w[i - 1], w[i - 1], 4, stride=2, padding=1))
        self.head = nn.Sequential(ConvNormAct(w[0], w[0], k, g, act), nn.Conv1d(w[0], p["channels"], 1))

    def encode(self, cond):
        return cond if self.cond_encoder is None else self.cond_encoder(cond)

    def forward(self, x, t, encoded):
        """x: [batch, channels, horizon], t: [batch, 1], encoded: [batch, c]."""
        phase = t * self.frequencies
        time_features = self.time_mlp(torch.cat([phase.sin(), phase.cos()], dim=1))
        g_act = self.act(torch.cat([time_features, encoded], dim=1))
        skips = []
        for i, blocks in enumerate(self.down):
            for b in blocks:
                x = b(x, g_act)
            skips.append(x)
            if i < len(self.downsample):
                x = self.downsample[i](x)
        for b in self.mid:
            x = b(x, g_act)
        for blocks, upsample in zip(self.up, self.upsample):
            x = torch.cat([x, skips.pop()], dim=1)
            for b in blocks:
                x = b(x, g_act)
            x = upsample(x)
        return self.head(x)


def integrate_rk4(field, x0, steps):
    """Classic RK4 of dx/ds = field(s, x) from s = 0 to 1 in `steps` uniform steps."""
    x, h = x0.clone(), 1.0 / steps
    for k in range(steps):
        s = k * h
        k1 = field(s, x)
        k2 = field(s + h / 2, x + h / 2 * k1)
        k3 = field(s + h / 2, x + h / 2 * k2)
        k4 = field(s + h, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def median_ms(reps, run):
    run()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def measure(p, reps, generator):
    net = TemporalUnet(p)
    counts = sum(v.numel() for n, v in net.named_parameters() if not n.startswith("cond_encoder"))
    encoder = sum(v.numel() for v in net.cond_encoder.parameters()) if net.cond_encoder else 0
    if (counts, encoder) != (p["params"], p["encoder"]):
        sys.exit(f"parameter counts {counts} + {encoder}, expected {p['params']} + {p['encoder']}")
    shape = (p["channels"], p["horizon"])
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4, eps=1e-8, weight_decay=1e-5)

    def step():
        xt = torch.randn(TRAIN_BATCH, *shape, generator=generator)
        u = torch.randn(TRAIN_BATCH, *shape, generator=generator)
        t = torch.randn(TRAIN_BATCH, 1, generator=generator).abs().clamp(max=1.0)
        cond = torch.randn(TRAIN_BATCH, p["cond"], generator=generator)
        optimizer.zero_grad(set_to_none=True)
        loss = (net(xt, t, net.encode(cond)) - u).pow(2).mean()
        loss.backward()
        optimizer.step()

    figures = {"train_step_ms": median_ms(reps, step), "plan_ms": {}}
    for batch in PLAN_BATCHES:
        cond = torch.randn(batch, p["cond"], generator=generator)
        x0 = torch.randn(batch, *shape, generator=generator, dtype=torch.float64)

        @torch.inference_mode()
        def plan():
            encoded = net.encode(cond)
            field = lambda s, x: net(x.float(), torch.full((batch, 1), s), encoded).double()
            return integrate_rk4(field, x0, PLAN_STEPS)

        figures["plan_ms"][f"batch_{batch}"] = median_ms(reps, plan)
    return figures


def check_weights(path):
    from safetensors.torch import load_file

    try:
        tensors = load_file(path)
    except Exception as e:  # safetensors raises its own error types for unreadable files
        sys.exit(f"{path}: {e}")
    for name, p in PRESETS.items():
        net = TemporalUnet(p)
        if {k: v.shape for k, v in tensors.items()} == {k: v.shape for k, v in net.state_dict().items()}:
            net.load_state_dict(tensors, strict=True)
            return name
    sys.exit(f"{path}: its tensors match neither preset's names and shapes")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--weights", help="an `msfm export` model.safetensors to load strictly")
    parser.add_argument("--json", help="also write the report to this file")
    args = parser.parse_args()
    report = {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
              "train_batch": TRAIN_BATCH, "plan": {"solver": "rk4", "steps": PLAN_STEPS, "network_evaluations": 4 * PLAN_STEPS},
              "repetitions": args.reps, "statistic": "median milliseconds after one warm-up run"}
    if args.weights:
        report["weights"] = {"file": args.weights, "preset": check_weights(args.weights)}
    generator = torch.Generator().manual_seed(0)
    for threads in args.threads:
        torch.set_num_threads(threads)
        report[f"threads_{threads}"] = {name: measure(PRESETS[name], args.reps, generator) for name in args.presets}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            f.write(text + "\n")
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
