"""Run by tests/test_export.py with LeRobot's dataset package (`lerobot-dataset`, import
`ledataset`) in its own environment: read an export with `LeRobotDataset`, draw with the
documented sampler, print JSON.

argv: root n_draws seed; frame indices to read in full come on stdin as JSON.
"""

from __future__ import annotations

import json
import logging
import sys

import numpy as np
import torch

logging.disable(logging.WARNING)  # "torchcodec is not available" and the like

from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main() -> None:
    root, n, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    indices = json.loads(sys.stdin.read())
    ds = LeRobotDataset("collage/export", root=root)
    hf = ds.hf_dataset
    # The recipe: the float64 column from the dataset's Arrow table, in dataset index order
    # (items hold it as float32: LeRobot's to-torch transform makes floats float32).
    table = hf.data
    assert table.column("index").to_numpy().tolist() == list(range(len(hf)))
    weights = torch.as_tensor(table.column("sampling_weight").to_numpy(), dtype=torch.float64)
    episode = table.column("episode_index").to_numpy()
    sampler = torch.utils.data.WeightedRandomSampler(
        weights=weights,
        num_samples=n,
        replacement=True,
        generator=torch.Generator().manual_seed(seed),
    )
    drawn = np.fromiter(iter(sampler), np.int64, count=n)
    items, error = {}, None
    for i in indices:
        try:
            item = ds[i]
        except Exception as err:  # a video decoder this environment lacks: reported
            error = f"{type(err).__name__}: {err}"
            item = hf[i]
        items[str(i)] = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in item.items()}
    episodes = ds.meta.episodes
    print(
        json.dumps(
            {
                "len": len(ds),
                "num_episodes": ds.num_episodes,
                "fps": ds.fps,
                "codebase_version": ds.meta.info["codebase_version"],
                "video_keys": ds.meta.video_keys,
                "camera_keys": ds.meta.camera_keys,
                "tasks": list(ds.meta.tasks.index),
                "stats_keys": sorted(ds.meta.stats),
                "weights": weights.tolist(),
                "weights_dtype": str(weights.dtype),
                "episode_weights": [episodes[i]["sampling_weight"] for i in range(len(episodes))],
                "episode_counts": np.bincount(episode[drawn], minlength=ds.num_episodes).tolist(),
                "padding_drawn": int((weights.numpy()[drawn] == 0).sum()),
                "items": items,
                "getitem_error": error,
            }
        )
    )


if __name__ == "__main__":
    main()
