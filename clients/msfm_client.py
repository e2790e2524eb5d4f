"""What every simulator client of `msfm serve` shares: the HTTP calls, msfm's per-plan noise
rule, the episode-file schema of `msfm eval` (so `msfm report` draws a client's results), and the
interval statistics. Standard library only: each client runs in its own pinned venv."""

import json
import math
import os
import urllib.error
import urllib.request

NOISE_SEED_SALT = 0x9E3B_C10C_ED10_0B5E
MASK64 = (1 << 64) - 1


def plan_seed(episode_seed, step):
    """msfm_eval::plan_seed: the seed of episode `episode_seed`'s plan after `step` actions."""
    return NOISE_SEED_SALT ^ (((episode_seed << 32) | step) & MASK64)


def parse_range(text, flag="--seeds"):
    """`a..b` (end excluded) or one number."""
    a, sep, b = text.partition("..")
    try:
        start, end = (int(a), int(b)) if sep else (int(a), int(a) + 1)
    except ValueError:
        raise SystemExit(f"{flag} {text!r}: expected a..b (end excluded) or one number")
    if end <= start:
        raise SystemExit(f"{flag} {text!r}: empty range")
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


def new_record(seed, init_state, coverage):
    """One episode in `msfm eval`'s schema (`msfm_eval::EpisodeRecord`); coverage is the task's
    progress in [0, 1]."""
    return {
        "seed": seed, "success": False, "steps_to_success": None, "steps": 0, "max_reward": 0.0,
        "max_coverage": coverage, "final_coverage": coverage, "off_proxy": None, "off_proxy_per_plan": [],
        "init_state": list(init_state), "actions": [], "disturbances": [],
    }


def write_atomic(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def result_name(base, seeds, full_seeds, max_steps, full_steps):
    """`base`, with `-seeds<a>-<b>` and `-steps<n>` when an evaluation covers only part of the
    protocol (msfm's rule), so a partial run never takes the full one's name."""
    name = base
    if (seeds.start, seeds.stop) != (full_seeds.start, full_seeds.stop):
        name += f"-seeds{seeds.start}-{seeds.stop}"
    if max_steps != full_steps:
        name += f"-steps{max_steps}"
    return name


def refuse_overwrite(run, name, force):
    """Exits when `<run>/eval/<name>.json` holds an earlier result and `force` is not set."""
    path = os.path.join(run, "eval", name + ".json")
    if os.path.exists(path) and not force:
        raise SystemExit(f"{path} holds an earlier evaluation with these parameters; pass --force to replace it")


def write_results(run, name, records, totals):
    """`<run>/eval/<name>.jsonl` (one line per episode) and `<name>.json` (the totals, with the
    success count and its Wilson interval, and the means every evaluation reports); returns
    the totals."""
    out = os.path.join(run, "eval")
    os.makedirs(out, exist_ok=True)
    for r in records:
        r["success"] = r["steps_to_success"] is not None
        r["off_proxy"] = summary(r["off_proxy_per_plan"])
    episodes_file = os.path.join(out, name + ".jsonl")
    write_atomic(episodes_file, "".join(json.dumps(r) + "\n" for r in records))
    n, k = len(records), sum(r["success"] for r in records)
    mean = lambda key: sum(r[key] for r in records) / n  # noqa: E731
    totals = dict(totals)
    totals.update({
        "episodes": n,
        "success": {"count": k, "rate": k / n, "wilson95": wilson(k, n)},
        "mean_max_reward": mean("max_reward"), "mean_final_coverage": mean("final_coverage"),
        "mean_max_coverage": mean("max_coverage"),
        "steps_to_success": summary([r["steps_to_success"] for r in records if r["success"]]),
        "off_proxy_per_plan": summary([v for r in records for v in r["off_proxy_per_plan"]]),
        "episodes_file": episodes_file,
    })
    write_atomic(os.path.join(out, name + ".json"), json.dumps(totals, indent=1))
    return totals
