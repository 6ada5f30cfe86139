"""Small-batch latency of `Engine.forward` on CUDA, device arrays in and out: Python wall
time per call (median of --calls calls, no synchronisation between them) and device time
per call (CUDA events around one call, median of 50), with and without the input check,
with new outputs every call or the caller's own (`out=`, which replays a captured graph).

    python bench/latency.py --json bench/out/latency.json
"""
import argparse
import statistics
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", default="1,16,256", help="comma-separated batch sizes")
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--json", help="write rows here")
    args = ap.parse_args(argv)

    import warp as wp

    from smplgpu import Engine, ForwardOutput, benchmark, synthetic_model
    model = synthetic_model()
    engine = Engine(model, backend="warp", device="cuda:0", precision=args.precision)
    dev = engine.native_device
    rows = []
    for batch in map(int, args.batch.split(",")):
        pose, betas, trans = (wp.array(a, device=dev) for a in
                              benchmark.random_inputs(batch, model.n_joints, model.n_betas, seed=batch))
        out = ForwardOutput(*(wp.empty(shape, dtype=float, device=dev) for shape in (
            (batch, model.n_verts, 3), (batch, model.n_joints, 3), (batch, model.n_joints, 3, 4))))
        for check in (True, False):
            for own in (False, True):
                call = lambda c=check, o=(out if own else None): engine.forward(  # noqa: E731
                    pose, betas, trans, check_inputs=c, out=o)
                for _ in range(20):  # compile, capture, warm caches
                    call()
                wp.synchronize_device(dev)
                wall = []
                for _ in range(args.calls):
                    t0 = time.perf_counter()
                    call()
                    wall.append(time.perf_counter() - t0)
                wp.synchronize_device(dev)
                device = []
                for _ in range(50):
                    start, end = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)
                    wp.record_event(start)
                    call()
                    wp.record_event(end)
                    wp.synchronize_event(end)
                    device.append(wp.get_event_elapsed_time(start, end) * 1e-3)
                row = {"batch": batch, "check_inputs": check, "out": own, "precision": args.precision,
                       "python_wall_s": statistics.median(wall), "device_s": statistics.median(device),
                       "calls": args.calls, "device_name": engine.device_info["name"]}
                if not own:  # inputs at new addresses each time (the old ones kept): launched
                    # one by one, not as a replayed graph, so each kernel is timed
                    held = []
                    row["kernel_s"] = kernel_times(wp, lambda c=check, h=held: engine.forward(
                        *h.append([wp.clone(a) for a in (pose, betas, trans)]) or h[-1], check_inputs=c))
                rows.append(row)
                print(f"B={batch:4d} check_inputs={check!s:5} out={own!s:5} python {row['python_wall_s'] * 1e6:7.1f} us"
                      f"  device {row['device_s'] * 1e6:7.1f} us", flush=True)
                for name, t in row.get("kernel_s", {}).items():
                    print(f"kernel {name[:60]:60s} {t * 1e6:8.1f} us", flush=True)
    if args.json:
        benchmark.write_json(rows, args.json)
    return 0


def kernel_times(wp, call, repeats=20):
    """Median device time of each kernel and copy of one call, by Warp's activity timer."""
    per_name = {}
    for _ in range(repeats):
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        call()
        seen = {}
        for r in wp.timing_end():
            seen[r.name] = seen.get(r.name, 0.0) + r.elapsed * 1e-3
        for name, t in seen.items():
            per_name.setdefault(name, []).append(t)
    return {name: statistics.median(ts) for name, ts in per_name.items()}


if __name__ == "__main__":
    sys.exit(main())
