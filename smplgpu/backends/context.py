"""A Context per (backend, device): the one place that holds a device's handles.

    ctx = device_context("opencl", "opencl:0:0")  # made once per (backend, device) per process
    ctx.backend, ctx.device                  names ("opencl", "opencl:0:0")
    ctx.native                               the handle arrays are made with: a Warp
                                             device, a pyopencl.CommandQueue (its
                                             .context is the OpenCL context), or None
    ctx.feature("fit_loop")                  the backend's class for a feature (registry)
    ctx.program("lbs.cl", options)           OpenCL: kernels/<file> built once per options
    ctx.model_data(models, name, build)      what `build()` made for a model (or models)
                                             on this device: the uploaded model arrays
                                             that engines of one model share, a model's
                                             Fitter; made once, dropped with the model
    ctx.lock                                 held by every call that launches on the
                                             device (engines, fits): one at a time

Engines, fits and synth samplers on one device share its Context (one OpenCL context,
one queue), and naming a device again costs no probe. Calls from several threads take
`lock` for their whole length: what a launch uses is shared by every user of the device
(Warp CPU's tile arena and graph capture crashed when two engines of one device ran at
once in two threads, and so did the buffers of one engine). "auto" is resolved once per
feature and process, through the registry's one order (registry.AUTO_ORDER).
"""
from __future__ import annotations

import importlib.resources
import threading
import weakref

from .registry import auto_candidates, check_backend, feature_class

_contexts: dict = {}  # (backend, device name): Context
_auto: dict = {}  # feature: Context
_made = threading.Lock()  # contexts are made by one thread at a time


class Context:
    """One backend on one device (see the module's docstring)."""

    def __init__(self, backend: str, device: str, native):
        self.backend, self.device, self.native = backend, device, native
        self._model_data: dict = {}  # (ids of the models..., name): value; dropped with them
        self._lock = threading.Lock()  # for this object's own tables
        self.lock = threading.RLock()  # for calls on the device (re-entered by nested calls)

    def feature(self, name: str):
        """This backend's class (or function) for feature `name` (registry.REGISTRY)."""
        return feature_class(self.backend, name)

    def model_data(self, models, name: str, build):
        """`build()` for `models` (a model, or a sequence of models taken together) on
        this device, made on first use and held until one of them is freed (`build`'s
        value must not refer to them, or they are never freed)."""
        models = tuple(models) if isinstance(models, (list, tuple)) else (models,)
        key = (*map(id, models), name)
        with self._lock:
            held = self._model_data.get(key)
        if held is None:
            value = build()
            with self._lock:
                held = self._model_data.setdefault(key, value)
                if held is value:
                    for model in models:
                        weakref.finalize(model, self._model_data.pop, key, None)
        return held

    def __repr__(self):
        return f"Context({self.backend!r}, {self.device!r})"


class OpenCLContext(Context):
    """An OpenCL context and in-order queue of one device, and its built programs."""

    def __init__(self, dev):
        import pyopencl as cl

        from .opencl_device import device_name
        self.cl, self.cl_device = cl, dev
        self.cl_context = cl.Context([dev])
        super().__init__("opencl", device_name(dev), cl.CommandQueue(self.cl_context))
        self._programs: dict = {}

    @property
    def queue(self):
        return self.native

    def program(self, filename: str, options):
        """kernels/`filename` built for this context with `options` (a list of strings),
        once per options (as PyOpenCL's context_dependent_memoize; PyOpenCL's binary cache
        on disk makes a later process's build take milliseconds). A failed build raises a
        RuntimeError naming the source path and the options, and is not remembered."""
        key = (filename, tuple(options))
        with self._lock:
            prg = self._programs.get(key)
        if prg is None:
            from .opencl_device import quiet_build_logs
            path = importlib.resources.files("smplgpu.kernels").joinpath(filename)
            try:
                with quiet_build_logs():  # Intel's runtime logs every build, PoCL its warnings
                    prg = self.cl.Program(self.cl_context, path.read_text()).build(options=list(options))
            except self.cl.RuntimeError as e:
                raise RuntimeError(f"building {path} with {' '.join(options)} failed:\n{e}") from e
            with self._lock:
                prg = self._programs.setdefault(key, prg)
        return prg


def device_context(backend: str = "auto", device: str | None = None, feature: str = "engine") -> Context:
    """The Context of `backend` on `device` (None: the backend's default), made once per
    process. "auto" (device None) is the first of registry.AUTO_ORDER that implements
    `feature` and starts here, resolved once per feature; a RuntimeError gives every
    reason when none starts."""
    if backend != "auto":
        check_backend(backend, feature)
        return _context(backend, device)
    if device is not None:
        raise ValueError("device must be None with backend='auto'; name the backend to choose "
                         f"a device, got device={device!r}")
    if feature not in _auto:
        errors = []
        for name, kind in auto_candidates(feature):
            try:
                _auto[feature] = auto_context(name, kind)
                break
            except (ImportError, RuntimeError, ValueError) as e:
                errors.append(f"{name}: {e}")
        else:
            raise RuntimeError("no backend could start: " + "; ".join(errors))
    return _auto[feature]


def auto_context(backend, kind):
    """The Context of one of "auto"'s candidates (registry.auto_candidates)."""
    if kind == "cuda":
        from .warp_device import cuda_device_count
        if cuda_device_count() == 0:
            raise RuntimeError("no CUDA device")
        return _context(backend, "cuda:0")
    return _context(backend, kind)


def _context(backend, device):
    """The Context of a named backend; the device resolved to its canonical name first
    (None and "opencl:0:0" may name one device), then made once."""
    with _made:
        key = (backend, device)
        if key in _contexts:
            return _contexts[key]
        made = _make(backend, device)
        made = _contexts.setdefault((backend, made.device), made)
        _contexts[key] = made
        return made


def _make(backend, device):
    feature_class(backend, "engine")  # the backend's library, or how to install it
    if backend == "warp":
        from .warp_device import warp_device
        dev = warp_device(device)
        return _contexts.get(("warp", dev.alias)) or Context("warp", dev.alias, dev)
    if backend == "opencl":
        from .opencl_device import device_name, find_device
        dev = find_device(device)
        return _contexts.get(("opencl", device_name(dev))) or OpenCLContext(dev)
    if device not in (None, "cpu"):
        raise ValueError(f"device for the numpy backend must be None or 'cpu', got {device!r}")
    return Context("numpy", "cpu", None)
