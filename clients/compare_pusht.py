#!/usr/bin/env python3
"""Episode-by-episode agreement of two Push-T evaluations of the same protocol and policy
(e.g. `msfm eval pusht` in the native simulator and `clients/pusht_gym.py` in gym-pusht).

With msfm's per-plan noise both runs draw the same sources for the same (seed, step), so their
executed actions are identical until the simulators' states first differ; this prints, per
seed, both outcomes and the first step whose action differs by more than --tolerance pixels.
"""

import argparse
import json
import sys


def read(path):
    try:
        with open(path) as f:
            return {r["seed"]: r for r in map(json.loads, f)}
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{path}: {e}")


def first_divergence(a, b, tolerance):
    for step, (x, y) in enumerate(zip(a["actions"], b["actions"])):
        if max(abs(u - v) for u, v in zip(x, y)) > tolerance:
            return step
    return None if len(a["actions"]) == len(b["actions"]) else min(len(a["actions"]), len(b["actions"]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", help="episodes JSONL (e.g. eval/pusht-legacy-disturbed-best.jsonl)")
    parser.add_argument("second", help="episodes JSONL (e.g. eval/gympusht-legacy-disturbed-best.jsonl)")
    parser.add_argument("--tolerance", type=float, default=1e-6, help="pixels an action may differ by and still agree")
    args = parser.parse_args()
    a, b = read(args.first), read(args.second)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise SystemExit("the two files share no seed")
    rows = []
    for s in seeds:
        x, y = a[s], b[s]
        rows.append({
            "seed": s, "success": [x["success"], y["success"]], "max_reward": [x["max_reward"], y["max_reward"]],
            "steps": [x["steps"], y["steps"]], "first_divergent_step": first_divergence(x, y, args.tolerance),
        })
    agree = sum(r["success"][0] == r["success"][1] for r in rows)
    identical = sum(r["first_divergent_step"] is None for r in rows)
    print(json.dumps({
        "files": [args.first, args.second], "episodes": len(rows), "success_agreement": agree,
        "success": [sum(r["success"][0] for r in rows), sum(r["success"][1] for r in rows)],
        "mean_max_reward": [sum(r["max_reward"][k] for r in rows) / len(rows) for k in (0, 1)],
        "identical_action_sequences": identical, "tolerance_px": args.tolerance, "episodes_by_seed": rows,
    }, indent=1))


if __name__ == "__main__":
    sys.exit(main())
