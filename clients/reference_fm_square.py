#!/usr/bin/env python3
"""An independent FM on Square: the same rows msfm trains on (`msfm inspect --rows DIR`), the
same temporal U-Net (`pytorch_unet_bench.TemporalUnet`, the Square preset), the paper's FM
protocol written from the paper, not from msfm's code: the linear path from N(0, I) in
R^{64x13}, the loss per valid token ||du||^2 + 1/2 ||dM||_F^2 + dg^2 averaged over valid tokens
and the 13 coordinates, AdamW (lr 3e-4, weight decay 0.01), 1,000 linear warmup steps then
cosine to 3e-5 over 25,000 updates, global-norm clipping at 10, EMA 0.999, epochs of shuffled
batches of 256, t ~ U[0, 1 - 1e-6), the embedding fed 100 t. At each `--eval-at` update the EMA
weights plan for the first `--plans` validation horizons, 20 RK4 steps uniformly in t to 1 (in
float64 between float32 network calls), and the plans are measured as `msfm sample` measures
them: the mean pre-projection deviation ||M - Pi(M)||_F over valid tokens, the source retention
sum(x0 x1) / sum(x0^2) of rotation and position entries, and the rotation term of the
integrated score (squared geodesic angle between Pi(M) and the demonstration over the first four
tokens).

    bash clients/setup.sh pytorch
    target/release/msfm inspect --config configs/square_fm_scripted.toml --rows runs/square-rows
    clients/.venv/pytorch/bin/python clients/reference_fm_square.py --rows runs/square-rows \
        --eval-at 1000 2500 5000 --json fm-reference.json
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pytorch_unet_bench import PRESETS, TemporalUnet, integrate_rk4  # noqa: E402

HORIZON, WIDTH = 64, 13
TRANSLATION, ROTATION, GRIPPER = slice(0, 3), slice(3, 12), slice(12, 13)
TOTAL_UPDATES, WARMUP, LR, MIN_LR = 25_000, 1_000, 3e-4, 3e-5
TIME_SCALE = 100.0
SCORE_TOKENS = 4


def learning_rate(step):
    """Linear warmup to LR over WARMUP updates, then cosine to MIN_LR at TOTAL_UPDATES."""
    if step < WARMUP:
        return LR * (step + 1) / WARMUP
    progress = min(1.0, (step - WARMUP) / (TOTAL_UPDATES - WARMUP))
    return MIN_LR + 0.5 * (LR - MIN_LR) * (1.0 + math.cos(math.pi * progress))


def load(rows, split):
    targets = np.load(os.path.join(rows, f"{split}_targets.npy")).reshape(-1, HORIZON, WIDTH)
    conditions = np.load(os.path.join(rows, f"{split}_conditions.npy"))
    mask = np.load(os.path.join(rows, f"{split}_mask.npy")).astype(bool)
    # Channels first for Conv1d: [rows, 13, 64].
    return torch.from_numpy(targets).permute(0, 2, 1).contiguous(), torch.from_numpy(conditions), torch.from_numpy(mask)


def coordinate_weights():
    w = torch.ones(WIDTH)
    w[ROTATION] = 0.5
    return w


def loss_fn(w, u, mask, weights):
    """Weighted squared error per coordinate of a valid token (mask: [batch, 64])."""
    squares = (w - u).pow(2) * weights.view(1, WIDTH, 1) * mask.unsqueeze(1)
    return squares.sum() / (WIDTH * mask.sum())


def nearest_rotations(m):
    """Pi(M) by SVD with the determinant fix, for [..., 3, 3] float64."""
    u, _, vh = torch.linalg.svd(m)
    d = torch.sign(torch.linalg.det(u @ vh))
    fix = torch.ones_like(m[..., 0])
    fix[..., 2] = d
    return u @ torch.diag_embed(fix) @ vh


@torch.inference_mode()
def plan(net, x0, cond, steps=20):
    encoded = net.encode(cond)
    batch = x0.shape[0]
    field = lambda s, x: net(x.float(), torch.full((batch, 1), TIME_SCALE * s), encoded).double()
    return integrate_rk4(field, x0, steps)


def measure(net, targets, cond, mask, seed):
    generator = torch.Generator().manual_seed(seed)
    x0 = torch.randn(targets.shape, generator=generator, dtype=torch.float64)
    x1 = plan(net, x0, cond)
    tokens = lambda x: x.permute(0, 2, 1)  # [rows, 64, 13]
    sample, source, truth = tokens(x1), tokens(x0), tokens(targets.double())
    m = sample[..., ROTATION].reshape(*sample.shape[:2], 3, 3)
    projected = nearest_rotations(m)
    deviation = (m - projected).flatten(-2).norm(dim=-1)[mask].mean().item()
    retention = {}
    for name, part in (("rotation", ROTATION), ("position", TRANSLATION)):
        a, b = source[..., part][mask], sample[..., part][mask]
        retention[name] = ((a * b).sum() / (a * a).sum()).item()
    star = truth[..., ROTATION].reshape(*truth.shape[:2], 3, 3)
    first = mask[:, :SCORE_TOKENS]
    relative = projected[:, :SCORE_TOKENS].transpose(-1, -2) @ star[:, :SCORE_TOKENS]
    cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    rotation_term = torch.arccos(cos).pow(2)[first].mean().item()
    return {"rotation_deviation": deviation, "source_retention": retention, "rotation_term_rad2": rotation_term}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", required=True, help="the directory `msfm inspect --rows` wrote")
    parser.add_argument("--eval-at", type=int, nargs="+", default=[1000, 2500, 5000], help="updates at which to measure")
    parser.add_argument("--plans", type=int, default=256, help="validation horizons planned for")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--json", help="also write the report to this file")
    args = parser.parse_args()
    if sorted(args.eval_at) != args.eval_at or args.eval_at[0] < 1 or args.eval_at[-1] > TOTAL_UPDATES:
        sys.exit(f"--eval-at {args.eval_at}: increasing updates in 1..{TOTAL_UPDATES}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    train_x1, train_cond, train_mask = load(args.rows, "train")
    val_x1, val_cond, val_mask = load(args.rows, "val")
    val = (val_x1[: args.plans], val_cond[: args.plans], val_mask[: args.plans])
    net = TemporalUnet(PRESETS["square"])
    ema = TemporalUnet(PRESETS["square"])
    ema.load_state_dict(net.state_dict())
    ema.requires_grad_(False)
    optimizer = torch.optim.AdamW(net.parameters(), lr=LR, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)
    weights = coordinate_weights()
    generator = torch.Generator().manual_seed(args.seed + 1)
    report = {"torch": torch.__version__, "threads": args.threads, "rows": args.rows, "plans": args.plans,
              "train_rows": int(train_x1.shape[0]), "evaluations": []}
    order, cursor, losses, start = torch.randperm(train_x1.shape[0], generator=generator), 0, [], time.time()
    for step in range(args.eval_at[-1]):
        if cursor + 256 > order.numel():
            order, cursor = torch.randperm(train_x1.shape[0], generator=generator), 0
        index = order[cursor : cursor + 256]
        cursor += 256
        x1, cond, mask = train_x1[index], train_cond[index], train_mask[index]
        x0 = torch.randn(x1.shape, generator=generator)
        t = torch.rand(x1.shape[0], 1, generator=generator) * (1 - 1e-6)
        xt = (1 - t.view(-1, 1, 1)) * x0 + t.view(-1, 1, 1) * x1
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step)
        optimizer.zero_grad(set_to_none=True)
        loss = loss_fn(net(xt, TIME_SCALE * t, net.encode(cond)), x1 - x0, mask, weights)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        optimizer.step()
        with torch.no_grad():
            for e, p in zip(ema.parameters(), net.parameters()):
                e.mul_(0.999).add_(p, alpha=0.001)
        losses.append(loss.item())
        if step + 1 in args.eval_at:
            figures = measure(ema, *val, seed=args.seed + 2)
            figures.update(update=step + 1, train_loss_last_500=float(np.mean(losses[-500:])), seconds=time.time() - start)
            report["evaluations"].append(figures)
            print(json.dumps(figures), flush=True)
    text = json.dumps(report, indent=2)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            f.write(text + "\n")
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
