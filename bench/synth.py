"""`smplgpu synth` throughput: samples/s for a dataset of 1M samples (joints and 2D
joints: forward kinematics only), and for a smaller one with body bounding boxes
(full skinning). Writes JSON.

    python bench/synth.py --count 1000000 --json bench/out/synth_cpu.json
"""
import argparse
import os
import shutil
import sys
import tempfile
import time

from smplgpu.benchmark import versions, write_json
from smplgpu.synth import SynthSettings, run_synth


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--count", type=int, default=1_000_000)
    p.add_argument("--bbox-count", type=int, default=50_000, help="samples for the run with bboxes")
    p.add_argument("--backend", default="auto")
    p.add_argument("--device")
    p.add_argument("--json")
    args = p.parse_args()
    rows = []
    for outputs, count in ((("joints", "joints2d"), args.count), (("joints", "joints2d", "bbox"), args.bbox_count)):
        out = tempfile.mkdtemp(prefix="smplgpu-synth-")
        t0 = time.perf_counter()
        run_synth(SynthSettings(outdir=out, count=count, outputs=outputs, backend=args.backend,
                                device=args.device, progress=sys.stderr.isatty()))
        wall = time.perf_counter() - t0
        size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
        shutil.rmtree(out)
        rows.append({"bench": "synth", "outputs": list(outputs), "count": count, "wall_s": wall,
                     "samples_per_s": count / wall, "bytes": size, "backend": args.backend,
                     "versions": versions(), "date": time.strftime("%Y-%m-%d")})
        print(f"{count} samples ({', '.join(outputs)}): {wall:.1f} s, {count / wall:.0f} samples/s, "
              f"{size / 1e6:.0f} MB")
    if args.json:
        write_json(rows, args.json)


if __name__ == "__main__":
    main()
