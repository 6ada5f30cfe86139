"""Reading datasets written by `smplgpu synth`: shards are plain .npz files."""
from __future__ import annotations

import builtins
import json
import os

import numpy as np


class Dataset:
    """`for shard in Dataset(outdir)` yields each shard as a mapping of arrays
    (betas, pose, trans, joints, joints2d, cam_K, cam_R, cam_t, bbox, ...)."""

    def __init__(self, outdir):
        self.outdir = os.fspath(outdir)
        path = os.path.join(self.outdir, "manifest.json")
        if not os.path.exists(path):
            raise ValueError(f"{self.outdir}: no manifest.json (not an `smplgpu synth` output)")
        with builtins.open(path) as f:
            self.manifest = json.load(f)

    @property
    def shard_files(self):
        return [os.path.join(self.outdir, name) for name in sorted(self.manifest["shards"])]

    def __len__(self):
        return sum(v["samples"] for v in self.manifest["shards"].values())

    def __iter__(self):
        for path in self.shard_files:
            with np.load(path, allow_pickle=False) as shard:
                yield {k: shard[k] for k in shard.files}


def open(outdir) -> Dataset:  # noqa: A001 - the documented name, smplgpu.dataset.open
    return Dataset(outdir)
