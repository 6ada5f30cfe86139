"""Reading datasets written by `smplgpu synth`: shards are plain .npz files."""
from __future__ import annotations

import os

import numpy as np

from ..synth.sampling import intrinsics
from .manifest import NAME, Manifest, has_manifest


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def shard_index(name: str) -> int:
    """The index of the shard named `name` (shard_name's inverse)."""
    return int(name[len("shard_"):-len(".npz")])


class Dataset:
    """`for shard in Dataset(outdir)` yields each shard as a mapping of arrays
    (index, gender, betas, pose, trans, joints, joints2d, cam_K, cam_R, cam_t, bbox, ...;
    `expression` where synth drew SMPL-X expression components).
    Shards store what the settings imply compactly (format 3: gender as a code into
    the settings' table, no index, intrinsics as cam_focal and cam_center); they are
    given back decoded, with the stored arrays too."""

    def __init__(self, outdir):
        self.outdir = os.fspath(outdir)
        if not has_manifest(self.outdir):
            raise ValueError(f"{self.outdir}: no {NAME} (not an `smplgpu synth` output)")
        manifest = Manifest(self.outdir, "synth", readonly=True)
        manifest.close()
        self.settings = manifest.get("settings")
        self.shards = {unit: entry for unit, entry in manifest.entries.items()
                       if entry.get("state") == "done" and unit.startswith("shard_")}

    @property
    def shard_files(self):
        return [os.path.join(self.outdir, name) for name in sorted(self.shards)]

    def __len__(self):
        return sum(v["samples"] for v in self.shards.values())

    def __iter__(self):
        for path in self.shard_files:
            with np.load(path, allow_pickle=False) as shard:
                yield self._decoded({k: shard[k] for k in shard.files}, path)

    def _decoded(self, shard, path):
        if "index" in shard:  # format 2 stored every field as it is given
            return shard
        first = shard_index(os.path.basename(path)) * self.settings["shard_size"]
        codes = shard["gender"]
        return {"index": np.arange(first, first + len(codes)),
                **shard, "gender": np.array(self.settings["gender_codes"], dtype="<U7")[codes],
                "cam_K": intrinsics(shard["cam_focal"], shard["cam_center"])}


def open(outdir) -> Dataset:  # noqa: A001 - the documented name, smplgpu.dataset.open
    return Dataset(outdir)
