"""`smplgpu synth` throughput: samples/s and bytes/s written for a dataset with joints
and 2D joints (forward kinematics only) and for a smaller one with the bounding boxes
of the projected meshes (full skinning), beside the disk's sequential write rate
measured in the same run (dd-style: 1 GiB written and fsynced in the output folder).
Writes JSON.

    python bench/synth.py --count 1000000 --json bench/out/synth_cpu.json
"""
import argparse
import os
import shutil
import sys
import tempfile
import time

from helpers import disk_write_rate, host_profile, provenance

from smplgpu.benchmark import write_json
from smplgpu.jobs.synth import SynthSettings, run_synth


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--count", type=int, default=1_000_000)
    p.add_argument("--bbox-count", type=int, default=50_000, help="samples for the run with bboxes")
    p.add_argument("--backend", default="auto")
    p.add_argument("--device")
    p.add_argument("--writers", type=int, default=SynthSettings.writers, help="shard writer threads")
    p.add_argument("--dir", help="where the datasets are written (default: the temporary folder)")
    p.add_argument("--json")
    p.add_argument("--profile", action="store_true",
                   help="the joints-only run under cProfile: the main thread's functions by time of their own")
    args = p.parse_args()
    disk = disk_write_rate(args.dir or tempfile.gettempdir())
    print(f"disk: {disk / 1e6:.0f} MB/s sequential write (fsync)")
    rows = []
    for outputs, count in ((("joints", "joints2d"), args.count), (("joints", "joints2d", "bbox"), args.bbox_count)):
        out = tempfile.mkdtemp(prefix="smplgpu-synth-", dir=args.dir)
        settings = SynthSettings(outdir=out, count=count, outputs=outputs, backend=args.backend,
                                 device=args.device, writers=args.writers, progress=sys.stderr.isatty())
        t0 = time.perf_counter()
        host = None
        if args.profile and not rows:
            _, _, host = host_profile(lambda: run_synth(settings), top=15)
        else:
            run_synth(settings)
        wall = time.perf_counter() - t0
        size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out) if f.startswith("shard_"))
        shutil.rmtree(out)
        rows.append({"bench": "synth", "outputs": list(outputs), "count": count, "wall_s": wall,
                     "samples_per_s": count / wall, "bytes": size, "bytes_per_sample": size / count,
                     "bytes_per_s": size / wall, "disk_write_bytes_per_s": disk, "backend": args.backend,
                     "writers": args.writers, **provenance()})
        if host:
            rows[-1]["host_own_s"] = {where: own for own, where, _ in host}
            for own, where, calls in host:
                print(f"  host {own:8.3f} s  {where[:70]} ({calls} calls)")
        print(f"{count} samples ({', '.join(outputs)}): {wall:.1f} s, {count / wall:.0f} samples/s, "
              f"{size / 1e6:.0f} MB ({size / count:.0f} B a sample), {size / wall / 1e6:.1f} MB/s "
              f"({100 * size / wall / disk:.1f}% of the disk's)")
    print(f"bbox rate / joints-only rate: {100 * rows[1]['samples_per_s'] / rows[0]['samples_per_s']:.1f}%")
    if args.json:
        write_json(rows, args.json)


if __name__ == "__main__":
    main()
