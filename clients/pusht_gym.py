#!/usr/bin/env python3
"""Push-T in the real gym-pusht 0.1.8, driven by `msfm serve`.

Runs the episodes of msfm's closed-loop protocol (`eval_protocol.json`: the same initial states
and the same block translations as `msfm eval pusht`) in lockstep: every step, all running
episodes send their observations in one `/act` request, so the server plans them in one batch,
exactly as the native evaluation does. Each plan's sources are seeded with msfm's per-plan rule
(`SALT ^ (seed << 32 | step)`), so the native simulator and gym-pusht see the same noise and a
difference between their episodes is a difference between the simulators.

Writes `<run>/eval/gympusht-<init>-<disturbed|nominal>-<checkpoint>.jsonl` (one line per
episode) and `.json` (the totals), in the schema of `msfm eval pusht`, so `msfm report` draws them;
named like `msfm eval pusht`'s (a part of the protocol adds `-seeds<a>-<b>` / `-steps<n>`), and an
earlier result is replaced only with `--force`.
"""

import argparse
import json
import math
import os
import sys
import time

import gymnasium as gym
import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import numpy as np

from msfm_client import Server, new_record, parse_range, plan_seed, refuse_overwrite, result_name, write_results

INNER = (7.0, 504.0)
SUCCESS_REWARD = 0.95
INIT_KEYS = {"legacy": "init_legacy_randomstate", "gym0.1.8": "init_gym_pusht_0.1.8"}


class Episode:
    def __init__(self, entry, init, disturb):
        self.seed = entry["seed"]
        self.env = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
        self.disturbances = {d["step"]: d["delta"] for d in entry["disturbances"]} if disturb else {}
        pose = entry[INIT_KEYS[init]]
        if init == "gym0.1.8":
            self.env.reset(seed=self.seed)
        else:
            # gym-pusht sets the block's position before its angle, which rotates the origin
            # about the centre of gravity: pass the pre-image so the origin lands on the pose.
            x, y, th = pose[2], pose[3], pose[4]
            preimage = [pose[0], pose[1], x - 45 * math.sin(th), y - 45 + 45 * math.cos(th), th]
            self.env.reset(seed=self.seed, options={"reset_to_state": preimage})
        state = self.state()
        error = max(abs(state[k] - pose[k]) for k in range(4))
        angle = abs((state[4] - pose[4] + math.pi) % (2 * math.pi) - math.pi)
        if error > 1e-6 or angle > 1e-9:
            raise SystemExit(f"seed {self.seed}: gym-pusht starts at {state}, the protocol says {pose}")
        self.record = new_record(self.seed, pose, self.env._get_coverage())
        self.record["max_coverage"] = 0.0
        self.done = False

    def state(self):
        return [float(v) for v in self.env.get_obs()]

    def disturb(self, step):
        """The protocol's translation: clipped so the whole T stays inside [7, 504]², at rest."""
        delta = self.disturbances.get(step)
        if delta is None:
            return
        block = self.env.block
        origin = block.position
        vertices = [block.local_to_world(v) for shape in block.shapes for v in shape.get_vertices()]
        x_lo, x_hi = min(v.x - origin.x for v in vertices), max(v.x - origin.x for v in vertices)
        y_lo, y_hi = min(v.y - origin.y for v in vertices), max(v.y - origin.y for v in vertices)
        x = min(max(origin.x + delta[0], INNER[0] - x_lo), INNER[1] - x_hi)
        y = min(max(origin.y + delta[1], INNER[0] - y_lo), INNER[1] - y_hi)
        block.position = (x, y)
        block.velocity = (0.0, 0.0)
        block.angular_velocity = 0.0
        self.record["disturbances"].append({"step": step, "block_xy": [x, y]})

    def act(self, action, off_manifold):
        _, reward, terminated, _, info = self.env.step(np.array(action, dtype=np.float64))
        r = self.record
        r["actions"].append(list(action))
        r["steps"] += 1
        r["off_proxy_per_plan"].append(off_manifold)
        r["final_coverage"] = float(info["coverage"])
        r["max_coverage"] = max(r["max_coverage"], float(info["coverage"]))
        r["max_reward"] = max(r["max_reward"], float(reward))
        if r["max_reward"] >= SUCCESS_REWARD and r["steps_to_success"] is None:
            r["steps_to_success"] = r["steps"]
        self.done = bool(terminated)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the msfm serve address")
    parser.add_argument("--run", required=True, help="the run directory whose eval/ receives the results")
    parser.add_argument("--checkpoint", default="best", help="the checkpoint name in the file names")
    parser.add_argument("--seeds", default="0..50", help="protocol seeds a..b (end excluded)")
    parser.add_argument("--init", choices=sorted(INIT_KEYS), default="legacy", help="initial-state mapping")
    parser.add_argument("--disturb", action="store_true", help="apply the protocol's block translations")
    parser.add_argument("--max-steps", type=int, help="step limit (default: the protocol's)")
    parser.add_argument("--protocol", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "pusht",
                                                           "eval_protocol.json"), help="eval_protocol.json")
    parser.add_argument("--token", default=os.environ.get("MSFM_TOKEN"), help="bearer token (default $MSFM_TOKEN)")
    parser.add_argument("--force", action="store_true", help="replace an earlier result with the same parameters")
    args = parser.parse_args()

    try:
        with open(args.protocol) as f:
            protocol = json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--protocol {args.protocol}: {e}")
    seeds = parse_range(args.seeds)
    if seeds.stop > len(protocol["seeds"]):
        raise SystemExit(f"--seeds {args.seeds}: {args.protocol} has seeds 0..{len(protocol['seeds'])}")
    max_steps = args.max_steps if args.max_steps is not None else protocol["max_steps"]
    base = f"gympusht-{args.init}-{'disturbed' if args.disturb else 'nominal'}-{args.checkpoint}"
    name = result_name(base, seeds, range(len(protocol["seeds"])), max_steps, protocol["max_steps"])
    refuse_overwrite(args.run, name, args.force)
    server = Server(args.url, args.token)
    info = server.call("GET", "/info")
    if info["observation"] != [{"key": "state", "width": 5}] or info["actions"]["width"] != 2:
        raise SystemExit(f"{args.url} serves a {info['task']} policy, not a Push-T one: {info['observation']}")

    episodes = [Episode(protocol["seeds"][s], args.init, args.disturb) for s in seeds]
    start = time.monotonic()
    plans, planning = 0, 0.0
    for step in range(max_steps):
        for e in episodes:
            if not e.done:
                e.disturb(step)
        active = [e for e in episodes if not e.done]
        if not active:
            break
        reply = server.call("POST", "/act", {
            "observations": [{"state": e.state()} for e in active],
            "seeds": [plan_seed(e.seed, step) for e in active],
        })
        planning += reply["planning_ms"] / 1e3
        plans += len(active)
        for e, plan in zip(active, reply["plans"]):
            e.act(plan["actions"][0], plan["off_manifold"])
    seconds = time.monotonic() - start

    totals = write_results(args.run, name, [e.record for e in episodes], {
        "run": args.run, "method": info["method"], "checkpoint": args.checkpoint, "init": args.init,
        "disturbed": args.disturb, "max_steps": max_steps,
        "sampler": {"steps": info["solver"]["steps"], "method": info["solver"]["rule"], "grid": info["solver"]["grid"]},
        "plans": plans, "seconds": seconds, "planning_seconds": planning,
    })
    print(json.dumps(totals, indent=1))


if __name__ == "__main__":
    sys.exit(main())
