"""Writes the Push-T replay (zarr) as a LeRobot dataset with lerobot's own dataset writer.

    clients/.venv/lerobot/bin/python clients/pusht_to_lerobot.py OUT [--zarr PATH] [--episodes N]

`observation.state` holds the replay's 5-d state `[agent x, agent y, block x, block y, block
angle]` and `action` its 2-d pusher target, both float32 as recorded, one frame per replay step
(10 fps), episodes in replay order. No images: msfm reads the low-dimensional columns only.
`--episodes N` writes the first N episodes (the small fixture CI reads). The zarr is read with
`zarr` 2, the library that wrote it.
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import zarr
from lerobot.datasets.lerobot_dataset import LeRobotDataset

FPS = 10


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the dataset directory to create (must not exist)")
    parser.add_argument(
        "--zarr",
        type=Path,
        default=Path(__file__).resolve().parents[1] / "../shared/data/pusht/pusht_cchi_v7_replay.zarr",
    )
    parser.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    args = parser.parse_args()
    if args.out.exists():
        print(f"{args.out}: already exists; msfm never overwrites a dataset", file=sys.stderr)
        return 2
    root = zarr.open(str(args.zarr), mode="r")
    states = np.asarray(root["data/state"], dtype=np.float32)
    actions = np.asarray(root["data/action"], dtype=np.float32)
    ends = np.asarray(root["meta/episode_ends"], dtype=np.int64)
    if args.episodes is not None:
        ends = ends[: args.episodes]
    features = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["agent_x", "agent_y", "block_x", "block_y", "block_angle"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["target_x", "target_y"]},
    }
    dataset = LeRobotDataset.create(
        repo_id="msfm/pusht_replay",
        fps=FPS,
        features=features,
        root=args.out,
        robot_type="pusht",
        use_videos=False,
    )
    start = 0
    for end in ends:
        for t in range(start, int(end)):
            dataset.add_frame({"observation.state": states[t], "action": actions[t], "task": "Push the T-shaped block onto the target."})
        dataset.save_episode()
        start = int(end)
    dataset.finalize()
    print(f"{args.out}: {len(ends)} episodes, {start} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
