"""The `smplgpu` command line."""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import sys

from . import training
from .backends.registry import auto_candidates, backend_names, feature_class
from .core.loaders import load_model
from .engine import PRECISIONS
from .fitting import BACKENDS as FIT_BACKENDS
from .formats.writers import FORMATS
from .jobs.cache import UP_CHOICES
from .jobs.manifest import NAME as MANIFEST_NAME
from .jobs.settings import DEFAULT_RAY_TIMEOUT
from .training.files import (
    GENDERS,
    PICTURES,
    check_paths,
    check_pickle_replaceable,
    check_pictures,
    load_indices,
    model_paths,
    read_subjects,
    write_model_pickle,
    write_pictures,
)
from .training.init import part_indices
from .training.solve import check_lambda


def _int_list(text):
    try:
        values = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"batch sizes must be >= 1, got {text!r}")
    return values


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """Choice names take any case (`--format PC2`, `--up Y`): an option whose choices are
    all lower case, with no type of its own, lowers what is typed before argparse checks
    it, so the command sees the canonical name. Subparsers are of this class too;
    argument groups add theirs without it (none has choices)."""

    def add_argument(self, *args, **kwargs):
        choices = kwargs.get("choices")
        if (choices is not None and "type" not in kwargs
                and all(isinstance(c, str) and c == c.lower() for c in choices)):
            kwargs["type"] = _lower_if_among(tuple(choices))
        return super().add_argument(*args, **kwargs)


def _lower_if_among(choices):
    def parse(text):  # anything else as typed: argparse's "invalid choice" quotes the user
        return text.lower() if text.lower() in choices else text
    return parse


def _choice_list(choices):
    def parse(text):
        values = text.lower().split(",")  # names take any case, as _Parser's choices do
        bad = [v for v in values if v not in choices]
        if bad:
            raise argparse.ArgumentTypeError(f"expected comma-separated values among {', '.join(choices)}, "
                                             f"got {', '.join(map(repr, bad))}")
        return list(dict.fromkeys(values))
    return parse


MODEL_NAMES = ("default", "synthetic")  # what load_model takes besides a file


def model_argument(option: str, value: str):
    """The model a command-line argument names; `option` is the argument as the user
    typed it (MODEL, --model, --init), which a missing file's error names."""
    if value not in MODEL_NAMES and not os.path.isfile(value):
        raise ValueError(f"{option} {value!r}: no model file there (or 'default', the built-in free body)")
    return load_model(value)


# --device without --backend: the backends that have each kind of device
BACKEND_DEVICES = {"warp": ("cuda", "cpu"), "opencl": ("opencl",), "numpy": ("cpu",)}
DEVICE_FORMS = {"cuda": "cuda or cuda:N", "cpu": "cpu", "opencl": "opencl:P:D"}


def backend_and_device(backend: str, device: str | None, feature: str = "engine"):
    """(backend, device) for a job from --backend and --device. With auto and a device:
    the first backend that "auto" tries for `feature` (registry.auto_candidates) which
    has a device of that kind and is installed, so --device cpu runs on Warp's CPU device,
    or on NumPy where "auto" prefers it (the fit) or Warp is missing. Device names take
    any case; the numpy backend's one device, cpu, is passed as None (the job's and
    fit's name for it)."""
    if device is None:
        return backend, None
    kind = device.split(":")[0].lower()
    if kind not in DEVICE_FORMS or (kind == "opencl" and not re.fullmatch(r"opencl:\d+:\d+", device.lower())):
        raise ValueError(f"--device {device!r}: expected {', '.join(DEVICE_FORMS.values())}")
    if backend == "auto":
        missing = []
        for name, auto_kind in auto_candidates(feature):
            if kind not in BACKEND_DEVICES[name] or auto_kind not in (None, kind):
                continue
            try:
                feature_class(name, "engine")  # its library is installed
            except ImportError as e:
                missing.append(str(e))
                continue
            backend = name
            break
        else:
            raise ImportError(f"--device {device}: no installed backend has it ({'; '.join(missing)})")
    if kind not in BACKEND_DEVICES[backend]:
        forms = " or ".join(DEVICE_FORMS[k] for k in BACKEND_DEVICES[backend])
        raise ValueError(f"--device {device!r} is not a device of --backend {backend} (its devices: {forms}; "
                         "or leave --device out for its default)")
    return backend, None if backend == "numpy" else device.lower()


def cmd_info(args):
    m = model_argument("MODEL", args.model)
    print(f"model        {m.name}")
    print(f"vertices     {m.n_verts}")
    print(f"faces        {m.faces.shape[0]}")
    print(f"joints       {m.n_joints}")
    print(f"betas        {m.n_betas}")
    print(f"expressions  {m.n_expressions}")
    print(f"pose blends  {m.n_pose_features}")
    print(f"influences   {m.n_influences} per vertex (exact sparse skinning)")
    height = m.v_template[:, 1].max() - m.v_template[:, 1].min()
    print(f"rest height  {height:.3f} m (Y extent)")
    for k, (name, parent) in enumerate(zip(m.joint_names, m.parents)):
        if args.joints:
            print(f"  {k:3d} {name:20s} parent {parent}")
    if m.extras:
        print("extras       " + ", ".join(f"{k} {v.shape}" for k, v in m.extras.items()))
    return 0


def cmd_bench(args):
    from . import benchmark
    from .core.random_model import synthetic_model
    model = model_argument("--model", args.model) if args.model else synthetic_model(seed=0)
    rows, skipped = benchmark.run_benchmark(model, backends=args.backend, batches=args.batch,
                                            with_smplx=not args.no_smplx, min_time=args.min_time,
                                            precisions=args.precision, vertex_dtypes=args.vertex_dtype,
                                            runs=args.runs)
    for line in skipped:
        print(f"skipped {line}", file=sys.stderr)
    if args.json:
        benchmark.write_json(rows, args.json)
    if args.plot:
        benchmark.plot(rows, args.plot)
    print(benchmark.table(rows))
    return 0


def cmd_cache(args):
    from .jobs.cache import CacheSettings, run_cache
    backend, device = backend_and_device(args.backend, args.device)
    settings = CacheSettings(outdir=args.outdir, model=args.model, format=args.format, fps=args.fps,
                             backend=backend, device=device, batch=args.batch,
                             dtype=args.dtype, workers=args.workers, strict=args.strict,
                             progress=not args.quiet, up=args.up, verify=args.verify,
                             precision=args.precision, ray=args.ray, ray_timeout=args.ray_timeout,
                             devices=tuple(args.devices or ()),
                             **({"writers": args.writers} if args.writers is not None else {}))
    summary = run_cache(args.motion, settings)
    print(summary.report())
    return 0 if summary.ok else 1


def cmd_fit(args):
    from .jobs.fit import FitSettings, run_fit
    backend, device = backend_and_device(args.backend, args.device, "fit_loop")
    settings = FitSettings(outdir=args.outdir, model=args.model, fps=args.fps, iterations=args.iterations,
                           backend=backend, device=device, up=args.up, strict=args.strict,
                           progress=not args.quiet, verify=args.verify)
    summary = run_fit(args.caches, settings)
    print(summary.report())
    return 0 if summary.ok else 1


def cmd_demo(args):
    from .jobs.demo import run_demo
    backend, device = backend_and_device(args.backend, args.device)
    written = run_demo(args.outdir, backend=backend, device=device, progress=not args.quiet)
    for what, path in written.items():
        print(f"{what:22s} {path}")
    return 0


def cmd_synth(args):
    from .jobs.synth import SynthSettings, run_synth
    backend, device = backend_and_device(args.backend, args.device, "synth")
    settings = SynthSettings(outdir=args.outdir, count=args.count, seed=args.seed, model=args.model,
                             motion=args.motion, shard_size=args.shard_size, outputs=tuple(args.outputs),
                             dtype=args.dtype, backend=backend, device=device,
                             image_size=(args.width, args.height), progress=not args.quiet,
                             precision=args.precision, ray=args.ray, ray_timeout=args.ray_timeout,
                             devices=tuple(args.devices or ()), betas=args.betas, expressions=args.expressions,
                             **({"writers": args.writers} if args.writers is not None else {}))
    summary = run_synth(settings, verify=args.verify)
    print(summary.report(args.outdir))
    return 1 if summary.failures else 0


LAMBDA_KEYS = ("Y", "U", "J", "P", "W")


def add_train_command(subparsers) -> None:
    """`smplgpu train REGISTRATIONS... -o MODEL.npz --init MODEL ...` on build_parser's
    subparsers."""
    d = training.Lambdas()
    p = subparsers.add_parser(
        "train", help="learn a body model from registrations (SMPL paper, Sec. 4)",
        description="Each REGISTRATIONS path is one subject's multi-pose registrations: a "
        "vertex cache (NPY, PC2, MDD, USD) or a folder of OBJ/PLY frames, all in --init's "
        "topology. --shapes caches hold the multi-shape set (every frame a different body). "
        "Writes the model twice, in smplx's .npz layout and as the published SMPL .pkl "
        "(SMPL_<GENDER>.pkl beside the .npz, which smplx.SMPL and smplx.create read), and a "
        "JSON report. Exit status 1 when training did not improve on the initial model "
        "(held out); the best model it had is written then.")
    p.add_argument("registrations", nargs="+", metavar="REGISTRATIONS", help="one cache per subject")
    p.add_argument("-o", "--output", required=True,
                   help="model .npz to write (SMPL_<GENDER>.pkl beside it); or a .pkl (the .npz beside it)")
    p.add_argument("--gender", default="neutral", choices=GENDERS,
                   help="the gender the .pkl's name declares, SMPL_<GENDER>.pkl (default neutral)")
    p.add_argument("--init", required=True,
                   help="model giving the template, faces, kinematic tree and start (file or 'default')")
    p.add_argument("--degrade", action="store_true",
                   help="start from --init's template with diffused weights, ring regressor, no 𝒫")
    p.add_argument("--shapes", nargs="+", default=None, metavar="CACHE", help="multi-shape set")
    p.add_argument("--held-out", nargs="+", default=None, metavar="CACHE",
                   help="one cache per subject, reported on, never trained on")
    p.add_argument("--segmentation", help=".npy of N part indices (default: --init's dominant joints)")
    p.add_argument("--symmetry", help=".npy of N mirror vertex indices (default: from the template)")
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--betas", type=int, default=10, help="shape components")
    p.add_argument("--influences", type=int, default=4, help="joints a vertex may be skinned to")
    p.add_argument("--fit-iterations", type=int, default=3)
    p.add_argument("--fit-vertices", type=int, help="fit poses on this many vertices (default all)")
    for key in LAMBDA_KEYS:
        p.add_argument(f"--lambda-{key.lower()}", type=float, default=getattr(d, key),
                       help=f"λ_{key} (finite, >= 0)")
    p.add_argument("--backend", default=None, choices=backend_names("training"),
                   help="where the model step runs: numpy (float64 reference; the default) or warp "
                   "(float64 kernels; the default with --device cuda or cuda:N)")
    p.add_argument("--device", help="with --backend warp: cuda, cuda:N or cpu (default: a GPU if any)")
    p.add_argument("--report", help="JSON report (default: OUTPUT with .report.json)")
    p.add_argument("--pictures", metavar="DIR",
                   help="write DIR/weights.png (dominant joint) and DIR/correctives.png (‖𝒫_i‖); "
                   "a file there that this project did not write is never replaced")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


def _train_paths(args, report_path, npz, pkl):
    """(outputs, inputs) of a train run for `check_paths`: the model (.npz, .pkl or None),
    the report and the pictures; every input path."""
    outputs = [("--output", npz, "the model file"), ("--report", report_path, "the report")]
    if pkl is not None:
        outputs.insert(1, ("--output", pkl, "the model's pickle"))
    if args.pictures:
        outputs += [("--pictures", os.path.join(args.pictures, name), "the picture") for name in PICTURES]
    inputs = [("registrations", path) for path in args.registrations]
    for option, paths in (("--shapes", args.shapes), ("--held-out", args.held_out)):
        inputs += [(option, path) for path in paths or ()]
    for option, path in (("--init", args.init), ("--segmentation", args.segmentation),
                         ("--symmetry", args.symmetry)):
        if path is not None:
            inputs.append((option, path))
    return outputs, inputs


# train's Python parameters as the options that set them, for its argument errors
TRAIN_OPTIONS = {"n_betas": "--betas", "iterations": "--iterations", "influences": "--influences",
                 "fit_iterations": "--fit-iterations", "fit_vertices": "--fit-vertices", "shapes": "--shapes"}


def _train_message(message: str) -> str:
    """A training argument error in the command's words: options, not parameters."""
    name = re.match(r"(\w+) must", message)
    if name and name.group(1) in TRAIN_OPTIONS:
        message = TRAIN_OPTIONS[name.group(1)] + message[len(name.group(1)):]
    return message.replace(" or None,", " (or left out),").replace("pass symmetry= (--symmetry)", "pass --symmetry")


def cmd_train(args) -> int:
    # every argument and path is checked before the hours of work and before any output
    lambdas = {key: getattr(args, f"lambda_{key.lower()}") for key in LAMBDA_KEYS}
    for key, value in lambdas.items():
        check_lambda(f"--lambda-{key.lower()}", value)
    report_path = args.report or os.path.splitext(args.output)[0] + ".report.json"
    backend = args.backend or ("warp" if (args.device or "").lower().startswith("cuda") else "numpy")
    backend, device = backend_and_device(backend, args.device)
    init = model_argument("--init", args.init)
    npz, pkl = model_paths(args.output, args.gender, init.n_joints)
    check_paths(*_train_paths(args, report_path, npz, pkl))
    if not args.output.lower().endswith(".pkl"):
        check_pickle_replaceable(pkl)  # a name train chose, not one the user gave
    if args.pictures:
        check_pictures(args.pictures)
    segmentation = load_indices("--segmentation", args.segmentation)
    symmetry = load_indices("--symmetry", args.symmetry)
    if args.degrade:
        # the parts come from the template as given: the diffused weights' dominant
        # joints lose small parts (toes), whose joints then have no ring
        segmentation = part_indices(init, segmentation)
        init = training.initial_model(init, segmentation)
    verts, subjects = read_subjects(args.registrations, init.n_verts)
    held_out = read_subjects(args.held_out, init.n_verts) if args.held_out else None
    shapes = read_subjects(args.shapes, init.n_verts)[0] if args.shapes else None
    try:
        result = training.train(verts, subjects, init, shapes=shapes, held_out=held_out,
                                segmentation=segmentation, symmetry=symmetry, n_betas=args.betas,
                                iterations=args.iterations, influences=args.influences,
                                lambdas=training.Lambdas(**lambdas), fit_iterations=args.fit_iterations,
                                fit_vertices=args.fit_vertices, backend=backend, device=device,
                                progress=not args.quiet, name=os.path.splitext(os.path.basename(args.output))[0])
    except ValueError as e:
        raise ValueError(_train_message(str(e))) from None
    training.write_report(result.report, report_path)  # first: a report JSON cannot hold writes nothing
    result.model.save_npz(npz)
    if pkl is not None:
        write_model_pickle(result.model, pkl)
    if args.pictures:
        write_pictures(args.pictures, init, result.model)
    last = result.report["iterations"][-1]
    print(f"{result.model}: {len(verts)} registrations of {len(args.registrations)} subjects, "
          f"rms {last['rms_mm']:.2f} mm after {len(result.report['iterations'])} iterations")
    if "held_out" in result.report:
        h = result.report["held_out"]
        print(f"held out: {h['trained']['mean_mm']:.2f} mm mean (initial model {h['initial']['mean_mm']:.2f} mm)")
    print(f"wrote {npz}, {pkl} and {report_path}" if pkl else
          f"wrote {npz} and {report_path} (no .pkl: the published layout is SMPL, SMPL-H and SMPL-X's)")
    if result.report.get("failure"):
        print(f"smplgpu train: {result.report['failure']}", file=sys.stderr)
        return 1
    return 0


def _devices(text):
    devices = [d.strip() for d in text.split(",") if d.strip()]
    if not devices:
        raise argparse.ArgumentTypeError(f"expected 'all' or comma-separated devices, got {text!r}")
    return devices


def _scale_out(parser):
    """--ray / --ray-timeout / --devices / --precision, shared by cache and synth."""
    parser.add_argument("--precision", default="fp32", choices=list(PRECISIONS),
                        help="the blend product's mode on CUDA (see README)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--ray", metavar="ADDRESS", help="run units on a Ray cluster: 'local' starts one "
                       "here, 'auto' joins the running one, or a cluster address (pip install 'smplgpu[ray]')")
    where.add_argument("--devices", type=_devices, metavar="LIST",
                       help="every device of this host, a worker each: 'all' (every CUDA device) or "
                       "e.g. cuda:0,cuda:1 (with --backend)")
    parser.add_argument("--ray-timeout", type=float, default=DEFAULT_RAY_TIMEOUT, metavar="SECONDS",
                        help="with --ray ADDRESS: stop if the cluster does not answer within this time "
                        f"(default {DEFAULT_RAY_TIMEOUT:g})")


def build_parser():
    p = _Parser(prog="smplgpu", description="Batch skinning of SMPL-family "
                                "body models on GPUs (Warp) and any OpenCL device.")
    sub = p.add_subparsers(dest="command", required=True)

    info = sub.add_parser("info", help="describe a body model file")
    info.add_argument("model", help="model .pkl/.npz, or 'default'")
    info.add_argument("--joints", action="store_true", help="list joints and parents")
    info.set_defaults(func=cmd_info)

    cache = sub.add_parser("cache", help="motion sequences to vertex caches, one per sequence",
                           description="Motion files (AMASS .npz, .smpl, pose .npy/.npz) to "
                           "vertex caches mirroring the input tree. Resumable: a rerun skips "
                           "what is complete. Exit status 1 if any sequence failed.")
    cache.add_argument("motion", nargs="+", metavar="MOTION", help="files, folders (recursive) or globs")
    cache.add_argument("-o", "--outdir", required=True, help="output folder")
    cache.add_argument("--model", default="default",
                       help="model file, or a folder of models chosen per sequence by gender "
                       "and type (default: the built-in free body)")
    cache.add_argument("--format", default="pc2", choices=list(FORMATS),
                       help="obj/ply: a folder <sequence>.obj.d/ of one file per frame")
    cache.add_argument("--fps", type=float, help="resample to this rate (default: keep the source rate)")
    cache.add_argument("--backend", default="auto", choices=["auto", "warp", "opencl", "numpy"])
    cache.add_argument("--device", help="e.g. cuda:0, cpu, opencl:0:0")
    cache.add_argument("--batch", type=int, default=1024, help="frames per kernel batch")
    cache.add_argument("--dtype", default="float32", choices=["float32", "float16"],
                       help="vertex dtype (float16 for --format npy)")
    cache.add_argument("--workers", type=int, default=4, help="reader threads")
    cache.add_argument("--writers", type=int,
                       help="threads writing outputs, several files at once (USD: one; default: one per "
                       "4 cores, up to 4)")
    cache.add_argument("--strict", action="store_true", help="stop at the first bad file")
    cache.add_argument("--up", default="source", choices=list(UP_CHOICES),
                       help="source: keep the input's axes (AMASS is Z-up) and declare them in USD; "
                       "y/z: rotate into that up axis")
    cache.add_argument("--verify", action="store_true",
                       help="on resume, check finished outputs' SHA-256 (size and frames are always checked)")
    cache.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _scale_out(cache)
    cache.set_defaults(func=cmd_cache)

    fitp = sub.add_parser("fit", help="vertex caches back to pose and shape (AMASS-style .npz)",
                          description="Vertex caches (NPY, PC2, MDD, USD, folders of OBJ/PLY frames) in the "
                          "model's topology to AMASS-style .npz that `smplgpu cache` reads, one per "
                          "sequence, mirroring the input tree; betas shared per sequence. Resumable; "
                          "exit status 1 if any sequence failed.")
    fitp.add_argument("caches", nargs="+", metavar="CACHE", help="files, folders (recursive) or globs")
    fitp.add_argument("-o", "--outdir", required=True, help="output folder")
    fitp.add_argument("--model", default="default", help="the model the caches were made with")
    fitp.add_argument("--fps", type=float, default=30.0, help="rate of caches that store none (NPY, PC2, OBJ/PLY)")
    fitp.add_argument("--iterations", type=int, default=4, help="Gauss-Newton iterations after the closed-form start")
    fitp.add_argument("--backend", default="auto", choices=FIT_BACKENDS)
    fitp.add_argument("--device", help="e.g. cuda:0, cpu, opencl:0:0")
    fitp.add_argument("--up", choices=["y", "z"],
                      help="the caches' up axis, written as up_axis: a USD's own upAxis; for caches that "
                      "declare none (PC2, MDD, NPY, OBJ/PLY) this, default z (AMASS's convention); a USD whose "
                      "upAxis is not --up fails")
    fitp.add_argument("--strict", action="store_true", help="stop at the first bad cache")
    fitp.add_argument("--verify", action="store_true", help="on resume, check finished outputs' SHA-256")
    fitp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    fitp.set_defaults(func=cmd_fit)

    demo = sub.add_parser("demo", help="the whole main job on the built-in free body",
                          description="Writes sample motions, vertex caches in every format "
                          "and pictures (contact sheet PNG, walk GIF) under OUTDIR.")
    demo.add_argument("-o", "--outdir", default="smplgpu-demo")
    demo.add_argument("--backend", default="auto", choices=["auto", "warp", "opencl", "numpy"])
    demo.add_argument("--device", help="e.g. cuda:0, cpu, opencl:0:0")
    demo.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(func=cmd_demo)

    synth = sub.add_parser("synth", help="synthetic dataset: bodies, poses, cameras, 2D/3D joints",
                           description=f"Shards of plain NumPy arrays plus the job's manifest, "
                           f"OUTDIR/{MANIFEST_NAME}; deterministic per (seed, shard), resumable. Read them with "
                           "smplgpu.dataset.open(OUTDIR).")
    synth.add_argument("-o", "--outdir", required=True)
    synth.add_argument("--count", type=int, required=True, help="samples")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--model", default="default", help="model file, or a folder for a gender mix")
    synth.add_argument("--motion", help="folder of motion files to draw poses from (default: procedural)")
    synth.add_argument("--shard-size", type=int, default=10000)
    synth.add_argument("--betas", type=int, metavar="N",
                       help="shape components drawn ~N(0, 1) (default: all the model's; more is refused)")
    synth.add_argument("--expressions", type=int, metavar="M",
                       help="SMPL-X expression components drawn ~N(0, 1) (default: 10 where the model "
                       "has expression components, else 0; more than the model's is refused)")
    synth.add_argument("--outputs", nargs="+", default=["joints", "joints2d", "bbox"],
                       choices=["joints", "joints2d", "bbox", "vertices", "vertices2d"],
                       help="(parameters and cameras are always kept)")
    synth.add_argument("--dtype", default="float16", choices=["float16", "float32"],
                       help="of vertices and vertices2d")
    synth.add_argument("--width", type=int, default=512)
    synth.add_argument("--height", type=int, default=512)
    synth.add_argument("--backend", default="auto", choices=["auto", "warp", "opencl", "numpy"])
    synth.add_argument("--device", help="e.g. cuda:0, cpu, opencl:0:0")
    synth.add_argument("--writers", type=int, help="threads writing shards while the device computes "
                       "the next (default: SynthSettings.writers, 2)")
    synth.add_argument("--verify", action="store_true", help="on resume, check finished shards' SHA-256")
    synth.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _scale_out(synth)
    synth.set_defaults(func=cmd_synth)

    add_train_command(sub)

    bench = sub.add_parser("bench", help="forward-pass throughput against batch size")
    bench.add_argument("--backend", nargs="+", default=["all"],
                       choices=["all", "warp", "warp-cpu", "opencl", "numpy"],
                       help="backends to time (default: every one that starts here)")
    bench.add_argument("--batch", type=_int_list, default=None,
                       help="comma-separated batch sizes (default 1,4,...,16384)")
    bench.add_argument("--model", help="model file (default: synthetic SMPL-size model)")
    bench.add_argument("--no-smplx", action="store_true", help="skip the smplx baseline")
    bench.add_argument("--min-time", type=float, default=0.3, help="seconds per measurement")
    bench.add_argument("--runs", type=_positive_int, default=1,
                       help="time every configuration this many times, interleaved; report the median")
    bench.add_argument("--precision", type=_choice_list(PRECISIONS), default=["fp32"],
                       help=f"comma-separated modes of the Warp CUDA GEMM, among {','.join(PRECISIONS)} "
                            "(each timed with its worst-case error; CPU backends compute in fp32)")
    bench.add_argument("--vertex-dtype", type=_choice_list(("float32", "float16")), default=["float32"],
                       help="comma-separated output types the CUDA kernel writes: float32, float16")
    bench.add_argument("--json", help="write JSON rows here")
    bench.add_argument("--plot", help="write a PNG plot here (and the roofline beside it on a known card)")
    bench.set_defaults(func=cmd_bench)
    return p


def _os_error(e: OSError) -> str:
    where = f"{e.filename}: " if e.filename else ""
    return f"{where}{e.strerror or e}"


@contextlib.contextmanager
def _warp_quiet(quiet: bool):
    """With -q, Warp's per-module "Module ... load on device" lines (INFO, on stdout)
    are held back for this command; the caller's log level is restored after it."""
    warp = None
    if quiet:
        try:
            import warp
        except ImportError:
            pass
    if warp is None:
        yield
        return
    level = warp.config.log_level
    warp.config.log_level = max(level, warp.LOG_WARNING)
    try:
        yield
    finally:
        warp.config.log_level = level


def main(argv=None):
    args = build_parser().parse_args(argv)
    if getattr(args, "batch", "unset") is None:
        from .benchmark import DEFAULT_BATCHES
        args.batch = list(DEFAULT_BATCHES)
    # warnings (a skipped motion file, a damaged manifest line) as one line each on stderr
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"smplgpu {args.command}: warning: %(message)s"))
    logging.getLogger("smplgpu").addHandler(handler)
    try:
        with _warp_quiet(getattr(args, "quiet", False)):
            return args.func(args)
    except (ValueError, TypeError, ImportError, RuntimeError) as e:
        print(f"smplgpu {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"smplgpu {args.command}: error: {_os_error(e)}", file=sys.stderr)
        return 2
    except MemoryError:  # one line, as a full disk is: what ran out, not where
        print(f"smplgpu {args.command}: error: out of memory (try a smaller --batch, or fewer or shorter inputs)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the job cleaned up on its way out; a traceback tells nothing more
        print(f"smplgpu {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:  # this command's: a later main() in the process (tests, scripts) prints its own once
        logging.getLogger("smplgpu").removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())
