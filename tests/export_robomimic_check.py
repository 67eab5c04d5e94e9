"""Run by tests/test_export.py with robomimic 0.3.0 importable: read an exported HDF5 with
robomimic's own `SequenceDataset`, draw with the documented sampler, print JSON.

argv: path frame_stack seq_length n_draws seed; indices to read come on stdin as JSON.
"""

from __future__ import annotations

import json
import sys

import h5py
import numpy as np
import robomimic.utils.obs_utils as ObsUtils
import torch
from robomimic.utils.dataset import SequenceDataset


def main() -> None:
    path, fs, sl, n, seed = sys.argv[1], *map(int, sys.argv[2:6])
    indices = json.loads(sys.stdin.read())
    ObsUtils.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": ["ee_pos", "state"], "rgb": ["front_image"]}}
    )
    ds = SequenceDataset(
        hdf5_path=path,
        obs_keys=("ee_pos", "state", "front_image"),
        dataset_keys=("actions", "rewards", "dones"),
        frame_stack=fs,
        seq_length=sl,
        pad_frame_stack=True,
        pad_seq_length=True,
        load_next_obs=False,
        hdf5_cache_mode=None,
    )
    # The recipe of docs/deploy.md: per-frame weights in ds.demos order.
    with h5py.File(path, "r") as f:
        weights = np.concatenate([f[f"data/{d}/sampling_weight"][:] for d in ds.demos])
    sampler = torch.utils.data.WeightedRandomSampler(
        weights=torch.as_tensor(weights),
        num_samples=n,
        replacement=True,
        generator=torch.Generator().manual_seed(seed),
    )
    drawn = np.fromiter(iter(sampler), np.int64, count=n)
    demo_of = [ds.demos.index(ds._index_to_demo_id[i]) for i in range(len(ds))]
    items = {}
    for i in indices:
        item = ds[i]
        items[str(i)] = {
            "demo": demo_of[i],
            "actions": item["actions"].tolist(),
            "ee_pos": item["obs"]["ee_pos"].tolist(),
            "state": item["obs"]["state"].tolist(),
            "front_image": np.asarray(item["obs"]["front_image"]).astype(int).tolist(),
        }
    print(
        json.dumps(
            {
                "len": len(ds),
                "demos": ds.demos,
                "n_weights": int(weights.size),
                "demo_counts": np.bincount(
                    np.asarray(demo_of)[drawn], minlength=len(ds.demos)
                ).tolist(),
                "padding_drawn": int((weights[drawn] == 0).sum()),
                "items": items,
            }
        )
    )


if __name__ == "__main__":
    main()
