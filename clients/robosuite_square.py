#!/usr/bin/env python3
"""robomimic Square (NutAssemblySquare) in robosuite 1.4.1, driven by `msfm serve`.

The env is built from the dataset's own `env_args`, except that the OSC_POSE controller is
absolute (`control_delta = false`): an action `[x, y, z, rx, ry, rz, g]` sets the grip site's
world-frame goal pose directly, which is what the server's decoded tokens are. Observations are
the dict `env.step` returns, named as robomimic names them (`object-state` is `object`), and
every plan is conditioned on the observation one env step earlier as well. Episodes run in
lockstep: every replanning step sends all running episodes' observations in one `/act`, so the
server plans them in one batch; the first `execute` goals of each plan are executed, then the
episode replans. Each episode has its own env; the envs are built and stepped in `--workers`
processes side by side (one per CPU by default; one worker steps in the client's process), and
since the batches are those of one process stepping every episode, the results do not depend on
the number of workers. Each plan's noise is seeded by msfm's per-plan rule from the episode's
reset seed, so FM and MSFM episodes are paired.
Success is the env's own check; an episode stops at its first success or after `--max-steps`.

Coverage and reward in the records are the task's progress: robosuite's shaped NutAssembly
reward (reach ≤ 0.1, grasp 0.35, lift ≤ 0.5, hover ≤ 0.7), 1 on success.

Writes `<run>/eval/robosuite-square-<checkpoint>.jsonl` (one line per episode) and `.json` (the
totals with the Wilson 95 % interval), in `msfm eval`'s schema, so `msfm report` draws them; a
part of the protocol adds `-seeds<a>-<b>` / `-steps<n>`, and an earlier result is replaced only
with `--force`. The totals time the evaluation: `seconds` all of it (the envs' setup included),
`setup_seconds` the slowest worker's env builds, `planning_seconds` the server's batches.

`--replay FILE` instead executes a demonstration's reconstructed absolute goals
(`msfm inspect --demo NAME`) from the demo's reset seed, with no server: the proof that the
goals' frames are the controller's.
"""

import argparse
import json
import multiprocessing
import os
import sys
import time

import numpy as np
import robosuite

from msfm_client import Server, new_record, parse_range, plan_seed, refuse_overwrite, result_name, write_results

# The protocol: 50 reset seeds no demonstration starts from, the paper's 500-step limit (Appendix H).
PROTOCOL_SEEDS = range(1000, 1050)
PROTOCOL_STEPS = 500

# robomimic's name for robosuite's object observable.
OBS_NAMES = {"object": "object-state"}


def default_hdf5():
    """msfm's default data root: `../shared/data` beside the checkout when it exists, else `data/`."""
    checkout = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    root = os.environ.get("MSFM_DATA")
    if root is None:
        shared = os.path.join(os.path.dirname(checkout), "shared", "data")
        root = shared if os.path.isdir(shared) else os.path.join(checkout, "data")
    return os.path.join(root, "robomimic", "square_scripted_low_dim.hdf5")


def read_env_args(path):
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return json.loads(f["data"].attrs["env_args"])
    except (OSError, KeyError, ValueError) as e:
        raise SystemExit(f"--hdf5 {path}: cannot read data/env_args: {e}")


def make_env(env_args):
    """The dataset's env with an absolute OSC_POSE controller."""
    kwargs = dict(env_args["env_kwargs"])
    controller = dict(kwargs["controller_configs"])
    controller["control_delta"] = False
    kwargs["controller_configs"] = controller
    # A soft reset starts where robosuite's default hard one does, bit for bit (the placement
    # sampler and the controller are reset either way), without compiling the MuJoCo model from
    # its XML again: one compile per env instead of two.
    kwargs["hard_reset"] = False
    env = robosuite.make(env_args["env_name"], **kwargs)
    # robosuite leaves joint positions and eef velocities inactive; robomimic's env wrapper
    # (EnvRobosuite, v0.3) activates them, so the data's 11 keys are all observed.
    for name in env.observation_names:
        if "joint_pos" in name or "eef_vel" in name:
            env.modify_observable(observable_name=name, attribute="active", modifier=True)
    return env


def observation(raw, keys):
    """One observation in the server's schema: `{key: [values]}` for the keys `/info` lists."""
    out = {}
    for entry in keys:
        key, width = entry["key"], entry["width"]
        name = OBS_NAMES.get(key, key)
        if name not in raw:
            raise SystemExit(f"the policy observes {key!r}, which robosuite's observation dict lacks: {sorted(raw)}")
        values = np.asarray(raw[name], dtype=np.float64).ravel()
        if values.size != width:
            raise SystemExit(f"the policy observes {key!r} with {width} values, robosuite gives {values.size}")
        out[key] = values.tolist()
    return out


class Episode:
    def __init__(self, env_args, seed):
        self.seed = seed
        self.env = make_env(env_args)
        # The dataset's reset rule (square_scripted_low_dim.meta.json): seed numpy's global
        # generator, which robosuite's placement sampler draws from, right before reset.
        np.random.seed(seed)
        self.raw = self.env.reset()
        self.previous = self.raw
        self.record = new_record(seed, self.env.sim.get_state().flatten().tolist(), self.progress())
        self.pending = []
        self.done = False

    def progress(self):
        if self.env._check_success():
            return 1.0
        return float(max(self.env.staged_rewards()))

    def act(self, action):
        self.previous = self.raw
        self.raw, _, _, _ = self.env.step(np.asarray(action, dtype=np.float64))
        r = self.record
        r["actions"].append([float(v) for v in action])
        r["steps"] += 1
        progress = self.progress()
        r["final_coverage"] = progress
        r["max_coverage"] = max(r["max_coverage"], progress)
        r["max_reward"] = r["max_coverage"]
        if progress == 1.0:
            r["steps_to_success"] = r["steps"]
            self.done = True


def replay(args):
    """Executes `msfm inspect --demo`'s commands from the demo's reset seed."""
    try:
        with open(args.replay) as f:
            goals = json.load(f)
        meta_path = os.path.splitext(goals["file"])[0] + ".meta.json"
        with open(meta_path) as f:
            seed = json.load(f)["demo_seed"][goals["demo"]]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"--replay {args.replay}: {e}")
    import h5py

    with h5py.File(goals["file"], "r") as f:
        demo = f["data"][goals["demo"]]
        first = {key: np.asarray(demo["obs"][key][0]) for key in demo["obs"]}
        rewards = np.asarray(demo["rewards"])
    demo_success = int(np.argmax(rewards > 0)) + 1 if rewards.max() > 0 else None
    episode = Episode(goals["env_args"], seed)
    reset_error = max(float(np.abs(np.asarray(episode.raw[OBS_NAMES.get(k, k)]) - v).max()) for k, v in first.items())
    start = time.monotonic()
    for command in goals["commands"]:
        episode.act(command)
        if episode.done:
            break
    result = {
        "demo": goals["demo"], "seed": seed, "demo_steps": len(goals["commands"]),
        "success": episode.done, "steps_to_success": episode.record["steps_to_success"],
        "demo_steps_to_success": demo_success,
        "max_progress": episode.record["max_coverage"], "reset_observation_error": reset_error,
        "seconds": time.monotonic() - start,
    }
    print(json.dumps(result, indent=1))
    return 0 if episode.done else 1


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the msfm serve address")
    parser.add_argument("--run", help="the run directory whose eval/ receives the results")
    parser.add_argument("--checkpoint", default="best", help="the checkpoint name in the file names")
    parser.add_argument("--seeds", default="1000..1050", help="reset seeds a..b (end excluded); the demos use 0..201")
    parser.add_argument("--max-steps", type=int, default=PROTOCOL_STEPS, help="env steps per episode at most")
    parser.add_argument("--hdf5", default=default_hdf5(), help="the dataset whose env_args build the env")
    parser.add_argument("--replay", help="execute these demo commands (msfm inspect --demo) instead of a policy")
    parser.add_argument("--token", default=os.environ.get("MSFM_TOKEN"), help="bearer token (default $MSFM_TOKEN)")
    parser.add_argument("--force", action="store_true", help="replace an earlier result with the same parameters")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="processes stepping the episodes side by side (default: one per CPU)")
    args = parser.parse_args()
    if args.replay:
        return replay(args)
    if not args.run:
        raise SystemExit("--run: needed to write the results (or give --replay)")
    if args.max_steps < 1:
        raise SystemExit(f"--max-steps {args.max_steps}: need at least one step")
    if args.workers < 1:
        raise SystemExit(f"--workers {args.workers}: need at least one")
    seeds = parse_range(args.seeds)
    name = result_name(f"robosuite-square-{args.checkpoint}", seeds, PROTOCOL_SEEDS, args.max_steps, PROTOCOL_STEPS)
    refuse_overwrite(args.run, name, args.force)

    server = Server(args.url, args.token)
    info = server.call("GET", "/info")
    actions = info["actions"]
    if actions["width"] != 7 or not info["previous_observation"]:
        raise SystemExit(f"{args.url} serves a {info['task']} policy, not a Square one: {info['observation']}")
    env_args = read_env_args(args.hdf5)
    workers = min(args.workers, len(seeds))
    start = time.monotonic()
    pool = Workers(env_args, info["observation"], seeds, workers)
    try:
        stats = evaluate(server, info, pool, seeds, args.max_steps, start)
        records = pool.records()
    finally:
        pool.close()
    seconds = time.monotonic() - start

    totals = write_results(args.run, name, records, {
        "run": args.run, "method": info["method"], "checkpoint": args.checkpoint, "env": env_args["env_name"],
        "robosuite": robosuite.__version__, "controller": "OSC_POSE absolute (control_delta = false)",
        "seeds": [seeds.start, seeds.stop], "max_steps": args.max_steps, "execute": actions["execute"],
        "sampler": {"steps": info["solver"]["steps"], "method": info["solver"]["rule"], "grid": info["solver"]["grid"]},
        "plans": stats["plans"], "seconds": seconds, "setup_seconds": pool.setup_seconds,
        "planning_seconds": stats["planning"], "workers": workers,
    })
    print(json.dumps(totals, indent=1))
    return 0


def evaluate(server, info, pool, seeds, max_steps, start):
    """The lockstep: at every env step, all running episodes without pending goals are planned
    together (in seed order, `max_batch` at a time), then every running episode executes one goal.
    The workers step their episodes side by side; the batches are those of one process stepping
    all of them, so the plans, and the results, do not depend on the number of workers."""
    order = {seed: at for at, seed in enumerate(seeds)}
    execute = info["actions"]["execute"]
    plans, planning = 0, 0.0
    needs = pool.first_needs
    for step in range(max_steps):
        replan = sorted((row for rows in needs for row in rows), key=lambda row: order[row["seed"]])
        planned = {}
        for at in range(0, len(replan), info["max_batch"]):
            batch = replan[at:at + info["max_batch"]]
            reply = server.call("POST", "/act", {
                "observations": [row["observation"] for row in batch],
                "previous_observations": [row["previous"] for row in batch],
                "seeds": [plan_seed(row["seed"], step) for row in batch],
            })
            planning += reply["planning_ms"] / 1e3
            plans += len(batch)
            for row, plan in zip(batch, reply["plans"]):
                planned[row["seed"]] = (plan["actions"][:execute], plan["off_manifold"])
        replies = pool.gather("act", planned)
        if not any(r["running"] for r in replies):
            break
        needs = [r["needs"] for r in replies]
        if (step + 1) % 50 == 0:
            solved = sum(r["solved"] for r in replies)
            print(f"step {step + 1}: {solved}/{len(seeds)} solved, {planning:.0f} s planning, "
                  f"{time.monotonic() - start:.0f} s", file=sys.stderr)
    return {"plans": plans, "planning": planning}


class Stepper:
    """One worker's episodes: builds an env per seed, then answers `act` (with plans by seed:
    takes them, executes one goal in every running episode, and answers whether any was running,
    the next needs and the episodes solved) and `records`. Its needs are the observations, under
    `keys`, of its running episodes without pending goals."""

    def __init__(self, env_args, keys, seeds):
        started = time.monotonic()
        self.keys = keys
        self.episodes = [Episode(env_args, seed) for seed in seeds]
        self.ready = {"setup": time.monotonic() - started, "needs": self.needs()}

    def needs(self):
        return [{"seed": e.seed, "observation": observation(e.raw, self.keys),
                 "previous": observation(e.previous, self.keys)}
                for e in self.episodes if not e.done and not e.pending]

    def answer(self, command, payload):
        if command == "records":
            return [e.record for e in self.episodes]
        for e in self.episodes:
            if e.seed in payload:
                goals, off_manifold = payload[e.seed]
                e.pending = list(goals)
                e.record["off_proxy_per_plan"].append(off_manifold)
        running = [e for e in self.episodes if not e.done]
        for e in running:
            e.act(e.pending.pop(0))
        return {"running": bool(running), "needs": self.needs(), "solved": sum(e.done for e in self.episodes)}


class InProcess:
    """A [`Stepper`] in this process behind a worker's end of the pipe: what `send` asks, `recv`
    answers. One worker steps here, since a worker process would import robosuite a second time
    (1.7 s)."""

    def __init__(self, stepper):
        self.stepper = stepper
        self.reply = ("ready", stepper.ready)

    def send(self, message):
        command, payload = message
        self.reply = (command, self.stepper.answer(command, payload))

    def recv(self):
        return self.reply

    def close(self):
        pass


class Workers:
    """The episodes, dealt round-robin to `count` steppers: with more than one, processes that
    build their envs side by side and step them on command; with one, [`InProcess`]."""

    def __init__(self, env_args, keys, seeds, count):
        self.seeds = seeds
        self.connections, self.processes = [], []
        if count == 1:
            self.connections.append(InProcess(Stepper(env_args, keys, list(seeds))))
        else:
            context = multiprocessing.get_context("spawn")
            for at in range(count):
                mine, theirs = context.Pipe()
                process = context.Process(target=worker, args=(theirs, env_args, keys, list(seeds[at::count])),
                                          daemon=True)
                process.start()
                theirs.close()
                self.connections.append(mine)
                self.processes.append(process)
        ready = [self.receive(c) for c in self.connections]
        self.setup_seconds = max(r["setup"] for r in ready)
        self.first_needs = [r["needs"] for r in ready]

    def receive(self, connection):
        try:
            kind, value = connection.recv()
        except EOFError:
            codes = [p.exitcode for p in self.processes]
            raise SystemExit(f"a robosuite worker died (exit codes {codes})")
        if kind == "error":
            raise SystemExit(value)
        return value

    def gather(self, command, payload=None):
        """Sends `command` with `payload` to every stepper and returns their answers in order."""
        for c in self.connections:
            c.send((command, payload))
        return [self.receive(c) for c in self.connections]

    def records(self):
        by_seed = {r["seed"]: r for rs in self.gather("records") for r in rs}
        return [by_seed[seed] for seed in self.seeds]

    def close(self):
        for c in self.connections:
            c.close()
        for p in self.processes:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()


def worker(connection, env_args, keys, seeds):
    """One process of [`Workers`]: a [`Stepper`] answering the parent's commands over `connection`."""
    try:
        stepper = Stepper(env_args, keys, seeds)
        connection.send(("ready", stepper.ready))
        while True:
            try:
                command, payload = connection.recv()
            except EOFError:
                return
            connection.send((command, stepper.answer(command, payload)))
    except SystemExit as e:
        connection.send(("error", str(e)))
    except Exception as e:  # reported by the parent, which exits non-zero
        connection.send(("error", f"robosuite worker: {type(e).__name__}: {e}"))


if __name__ == "__main__":
    sys.exit(main())
