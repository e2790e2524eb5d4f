#!/usr/bin/env python3
"""Push-T in the real gym-pusht 0.1.8, driven by `msfm serve`.

Runs the episodes of msfm's closed-loop protocol (`eval_protocol.json`: the same initial states
and the same block translations as `msfm eval pusht`) in lockstep: every step, all running
episodes send their observations in one `/act` request, so the server plans them in one batch,
exactly as the native evaluation does. Each plan's sources are seeded with msfm's per-plan rule
(`SALT ^ (seed << 32 | step)`), so the native simulator and gym-pusht see the same noise and a
difference between their episodes is a difference between the simulators.

Writes `<run>/eval/gympusht-<init>-<disturbed|nominal>-<checkpoint>.jsonl` (one line per
episode) and `.json` (the totals), in the schema of `msfm eval pusht`, so `msfm report` draws them.
"""

import argparse
import json
import math
import os
import sys
import time
import urllib.error
import urllib.request

import gymnasium as gym
import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import numpy as np

NOISE_SEED_SALT = 0x9E3B_C10C_ED10_0B5E
MASK64 = (1 << 64) - 1
INNER = (7.0, 504.0)
SUCCESS_REWARD = 0.95
INIT_KEYS = {"legacy": "init_legacy_randomstate", "gym0.1.8": "init_gym_pusht_0.1.8"}


def plan_seed(episode_seed, step):
    """msfm_eval::plan_seed: the seed of episode `episode_seed`'s plan after `step` actions."""
    return NOISE_SEED_SALT ^ (((episode_seed << 32) | step) & MASK64)


def parse_range(text):
    a, sep, b = text.partition("..")
    try:
        start, end = (int(a), int(b)) if sep else (int(a), int(a) + 1)
    except ValueError:
        raise SystemExit(f"--seeds {text!r}: expected a..b (end excluded) or one number")
    if end <= start:
        raise SystemExit(f"--seeds {text!r}: empty range")
    return range(start, end)


class Server:
    def __init__(self, url, token):
        self.url = url.rstrip("/")
        self.headers = {"Content-Type": "application/json"}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"

    def call(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.url + path, data=data, method=method, headers=self.headers)
        try:
            with urllib.request.urlopen(request, timeout=600) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as e:
            detail = e.read().decode(errors="replace")
            raise SystemExit(f"{method} {self.url}{path}: HTTP {e.code}: {detail}")
        except urllib.error.URLError as e:
            raise SystemExit(f"{method} {self.url}{path}: {e.reason}")


def summary(values):
    if not values:
        return {"mean": None, "median": None, "max": None}
    ordered = sorted(values)
    n = len(ordered)
    median = ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])
    return {"mean": sum(ordered) / n, "median": median, "max": ordered[-1]}


def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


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
        self.record = {
            "seed": self.seed, "success": False, "steps_to_success": None, "steps": 0, "max_reward": 0.0,
            "max_coverage": 0.0, "final_coverage": self.env._get_coverage(), "off_proxy": None,
            "off_proxy_per_plan": [], "init_state": list(pose), "actions": [], "disturbances": [],
        }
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


def write_atomic(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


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

    records = []
    for e in episodes:
        r = e.record
        r["success"] = r["steps_to_success"] is not None
        r["off_proxy"] = summary(r["off_proxy_per_plan"])
        records.append(r)
    name = f"gympusht-{args.init}-{'disturbed' if args.disturb else 'nominal'}-{args.checkpoint}"
    out = os.path.join(args.run, "eval")
    os.makedirs(out, exist_ok=True)
    episodes_file = os.path.join(out, name + ".jsonl")
    write_atomic(episodes_file, "".join(json.dumps(r) + "\n" for r in records))
    n, k = len(records), sum(r["success"] for r in records)
    mean = lambda key: sum(r[key] for r in records) / n  # noqa: E731
    totals = {
        "run": args.run, "method": info["method"], "checkpoint": args.checkpoint, "init": args.init,
        "disturbed": args.disturb, "episodes": n, "max_steps": max_steps,
        "success": {"count": k, "rate": k / n, "wilson95": wilson(k, n)},
        "mean_max_reward": mean("max_reward"), "mean_final_coverage": mean("final_coverage"),
        "mean_max_coverage": mean("max_coverage"),
        "steps_to_success": summary([r["steps_to_success"] for r in records if r["success"]]),
        "off_proxy_per_plan": summary([v for r in records for v in r["off_proxy_per_plan"]]),
        "sampler": {"steps": info["solver"]["steps"], "method": info["solver"]["rule"], "grid": info["solver"]["grid"]},
        "plans": plans, "seconds": seconds, "planning_seconds": planning, "episodes_file": episodes_file,
    }
    write_atomic(os.path.join(out, name + ".json"), json.dumps(totals, indent=1))
    print(json.dumps(totals, indent=1))


if __name__ == "__main__":
    sys.exit(main())
