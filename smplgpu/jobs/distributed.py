"""Units of a job on workers: Ray actors on a cluster (`--ray`), or one process per
device of this host (`--devices`). The driver plans (discovery, manifest, locks) and
alone appends the manifest as workers report finished units; each worker keeps its
engines and uploaded models between units and writes into the shared output folder
through the same temporary + rename path as a local run, under the driver job's id (so
a dead driver's temporaries are recognised and removed by the next job). Units are
deterministic: outputs equal a local run's for an equal fingerprint.

The pools drive only the job protocol: a kind (jobs.kind.JobKind, pickled to the
workers) says how its units are prepared and done; nothing here knows a kind's
internals."""
from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import importlib.util
import multiprocessing
import os
import subprocess
import sys
import time

from . import fingerprint
from .commit import writing_record
from .errors import JobError
from .ledger import WorkerLedger, until_done
from .library import ModelLibrary
from .manifest import SHARED_FILE_KIND

RAY_MISSING = "--ray needs Ray: pip install 'smplgpu[ray]'"
# How a driver joins the cluster, in RayPool and in check_ray_address's probe alike
RAY_INIT = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}


class _Count:
    """The progress bar a worker has: a count (frames, samples) the driver reads back."""

    total = 0

    def __init__(self):
        self.n = 0

    def update(self, n):
        self.n += n

    def set_postfix(self, **_):
        pass


class UnitWorker:
    """One worker: a device, and the engines and models it has uploaded so far."""

    def __init__(self, backend: str, device: str | None):
        self.backend, self.device = backend, device
        self._libraries, self._states = {}, {}

    def _library(self, spec):
        if spec not in self._libraries:
            self._libraries[spec] = ModelLibrary(spec)
        return self._libraries[spec]

    def _prepared(self, kind):
        """`kind` on this worker's device, and its state (engines, uploaded models)."""
        kind = kind.on_worker(self.backend, self.device)
        key = kind.worker_key()
        if key not in self._states:
            self._states[key] = kind.prepare(self._library(kind.settings.model))
        return kind, self._states[key]

    def identity(self, kind) -> dict:
        """What this worker computes with, for the job's fingerprint."""
        kind, state = self._prepared(kind)
        return fingerprint.compute_identity(kind.identity_engine(state))

    def pid(self) -> int:
        return os.getpid()

    def work(self, kind, outdir, fp, job_id, units, entries) -> dict:
        """Do `units` of a job of `kind` (the driver claimed them, and units whose input
        changed while read are redone here, once: ledger.redo); returns the summary,
        the records, the progress made and the stage times."""
        kind, state = self._prepared(kind)
        ledger = WorkerLedger(outdir, kind.name, job_id, fp, entries)
        summary, count = kind.new_summary(), _Count()
        t0 = time.perf_counter()
        stages = until_done(units, lambda todo: kind.work(todo, ledger, state, count, summary), ledger, poll=0)
        return {"summary": summary, "records": ledger.records, "stages": stages, "progress": count.n,
                "busy": time.perf_counter() - t0, "worker": f"{os.uname().nodename}:{os.getpid()}"}


# --- pools ----------------------------------------------------------------------------

class _Pool:
    """Hands chunks of units to workers, keeping each busy; subclasses say how a call
    reaches a worker."""

    workers: list

    def identity(self, kind) -> dict:
        identities = self._gather([(w, "identity", (kind,)) for w in self.workers])
        if any(i != identities[0] for i in identities):
            raise JobError("the workers compute with different backends, devices or versions "
                           f"({identities}); outputs would differ: give them one kind of device")
        return identities[0]

    def run(self, kind, plan, ledger, todo, bar) -> dict:
        """Every unit in `todo` through the workers, in chunks of about kind.chunk_size();
        the driver claims each unit as its chunk goes out and records what the workers
        report."""
        summary = plan.summary

        def chunked(units):
            chunks, chunk, size = [], [], 0
            for unit in units:
                chunk.append(unit)
                size += max(1, kind.progress(unit))
                if size >= kind.chunk_size():
                    chunks.append(chunk)
                    chunk, size = [], 0
            return chunks + ([chunk] if chunk else [])

        stages: dict = {}

        def call(chunk):
            mine = [unit for unit in chunk if ledger.take(unit)]
            if not mine:
                return None
            if kind.marks_writing:
                for unit in mine:
                    ledger.record(unit.rel, **writing_record(ledger, unit.rel, unit.out))
            # the records of what the worker may touch: its units' outputs and the files
            # its units' folders share (topology of point-only caches)
            folders = {os.path.dirname(u.rel) for u in mine}
            entries = {rel: e for rel, e in plan.manifest.entries.items()
                       if e.get("kind") == SHARED_FILE_KIND and os.path.dirname(rel) in folders}
            entries.update((u.rel, plan.manifest.get(u.rel)) for u in mine if plan.manifest.get(u.rel))
            return "work", (kind, plan.outdir, ledger.fp, ledger.job_id, mine, entries)

        def done(chunk, result):
            for rel, record in result["records"]:
                ledger.record(rel, **record)
            for unit in chunk:
                ledger.release(unit)
            summary.merge(result["summary"])
            bar.update(result["progress"])
            name = result["worker"]
            have = summary.workers.get(name, (0, 0.0))
            summary.workers[name] = (have[0] + result["progress"], have[1] + result["busy"])
            for k, v in result["stages"].items():
                stages[k] = stages.get(k, 0.0) + v

        until_done(todo, lambda units: self._feed(chunked(units), call, done), ledger)
        return {f"{k.split(' (')[0]} (summed over workers)": v for k, v in stages.items()}

    def _feed(self, items, call, done):
        """call(item) -> (method, args) or None (nothing to do); done(item, result) on
        the driver as results arrive, two items in flight per worker."""
        items = list(items)
        pending = {}  # handle -> item
        free = [w for w in self.workers for _ in range(2)]
        while items or pending:
            while items and free:
                item = items.pop(0)
                what = call(item)
                if what is None:
                    continue
                worker = free.pop(0)
                pending[self._submit(worker, *what)] = (item, worker)
            if not pending:
                continue
            handle, result = self._next(list(pending))
            item, worker = pending.pop(handle)
            free.append(worker)
            done(item, result)


class RayPool(_Pool):
    """An actor per GPU of a Ray cluster (or per CPU where there is none), restarted
    with its tasks retried elsewhere if its worker dies."""

    def __init__(self, address: str, backend: str):
        try:
            import ray
        except ImportError:
            raise ImportError(RAY_MISSING) from None
        self.ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            try:
                ray.init(address=address, **RAY_INIT)
            except Exception as e:  # noqa: BLE001 - Ray raises many kinds when it cannot start or connect
                raise JobError(f"--ray {address}: Ray could not start or reach the cluster "
                               f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
        resources = ray.cluster_resources()
        gpus, cpus = int(resources.get("GPU", 0)), max(1, int(resources.get("CPU", 1)))
        remote = ray.remote(UnitWorker)
        if gpus and backend in ("auto", "warp"):
            actor = remote.options(num_gpus=1, num_cpus=1, max_restarts=3, max_task_retries=3)
            self.workers = [actor.remote(backend, "cuda:0") for _ in range(gpus)]
        else:
            actor = remote.options(num_cpus=1, max_restarts=3, max_task_retries=3)
            self.workers = [actor.remote(backend, None) for _ in range(cpus)]

    def _gather(self, calls):
        return self.ray.get([getattr(w, m).remote(*a) for w, m, a in calls])

    def _submit(self, worker, method, args):
        return getattr(worker, method).remote(*args)

    def _next(self, handles):
        ready, _ = self.ray.wait(handles, num_returns=1)
        try:
            return ready[0], self.ray.get(ready[0])
        except self.ray.exceptions.RayTaskError as e:  # the worker's own exception, without Ray's traceback
            cause = getattr(e, "cause", None)
            raise (cause if isinstance(cause, Exception) else e) from None

    def pids(self):
        return self._gather([(w, "pid", ()) for w in self.workers])

    def close(self):
        for w in self.workers:
            self.ray.kill(w)
        if self._started:
            self.ray.shutdown()


class DevicePool(_Pool):
    """A worker process per device of this host (no cluster): the same worker as Ray's."""

    def __init__(self, devices, backend: str):
        context = multiprocessing.get_context("spawn")  # CUDA and OpenCL state does not fork
        self.workers = [concurrent.futures.ProcessPoolExecutor(1, mp_context=context, initializer=_start_worker,
                                                               initargs=(backend, d)) for d in devices]

    def _gather(self, calls):
        return [f.result() for f in [w.submit(_call, m, *a) for w, m, a in calls]]

    def _submit(self, worker, method, args):
        return worker.submit(_call, method, *args)

    def _next(self, handles):
        done, _ = concurrent.futures.wait(handles, return_when=concurrent.futures.FIRST_COMPLETED)
        handle = next(iter(done))
        try:
            return handle, handle.result()
        except concurrent.futures.process.BrokenProcessPool:
            raise JobError("a worker process died (killed, or out of memory); what it finished is "
                           "recorded and a rerun does the rest") from None

    def close(self):
        for w in self.workers:
            w.shutdown(cancel_futures=True)


_worker: UnitWorker | None = None


def _start_worker(backend, device):
    global _worker
    _worker = UnitWorker(backend, device)


def _call(method, *args):
    return getattr(_worker, method)(*args)


def expand_devices(devices) -> list:
    """`--devices cuda:0,cuda:1` or `all` (every CUDA device of this host)."""
    if list(devices) == ["all"]:
        import warp as wp
        wp.init()
        n = wp.get_cuda_device_count()
        if not n:
            raise JobError("--devices all: this host has no CUDA device")
        return [f"cuda:{i}" for i in range(n)]
    return list(devices)


def check_ray_address(address: str, timeout: float) -> None:
    """JobError unless Ray joins the cluster at `address` ('auto' or an address; 'local'
    starts one here) within `timeout` seconds: ray.init retries an unreachable address
    for minutes, printing as it goes. Tried in a child process killed at the timeout, so
    that this one holds no half-made connection and prints none of Ray's retries."""
    joined = getattr(sys.modules.get("ray"), "is_initialized", lambda: False)()
    if address == "local" or joined:  # RayPool uses the connection this process has
        return
    if importlib.util.find_spec("ray") is None:
        raise ImportError(RAY_MISSING)
    probe = f"import sys, ray; ray.init(address=sys.argv[1], **{RAY_INIT!r})"
    try:
        tried = subprocess.run([sys.executable, "-c", probe, address], capture_output=True, text=True,
                               timeout=timeout)
    except subprocess.TimeoutExpired:
        raise JobError(f"--ray {address}: the cluster did not answer within {timeout:g} s; check the "
                       "address, or give it longer with --ray-timeout") from None
    if tried.returncode != 0:
        said = [line for line in tried.stderr.splitlines() if line.strip()]
        raise JobError(f"--ray {address}: Ray could not reach the cluster "
                       f"({said[-1] if said else f'exit status {tried.returncode}'})")


def start_pool(ray: str | None, devices, backend: str) -> _Pool:
    if ray and devices:
        raise JobError("--ray and --devices exclude each other: on a cluster, Ray places the workers")
    if ray:
        return RayPool(ray, backend)
    if backend == "auto":
        backend = backend_of_devices(devices)
    return DevicePool(expand_devices(devices), backend)


def backend_of_devices(devices) -> str:
    """The backend a --devices list names by itself: warp for CUDA devices (`all` is
    every CUDA device), opencl for opencl:P:D; JobError where it names both or cpu
    (Warp's CPU device or NumPy: --backend says which)."""
    kinds = {"warp" if d == "all" or d.lower().startswith("cuda") else
             "opencl" if d.lower().startswith("opencl:") else None for d in devices}
    if len(kinds) != 1 or None in kinds:
        raise JobError(f"--devices {','.join(devices)} needs --backend (warp, opencl or numpy): "
                       "each device gets a worker of it")
    return kinds.pop()
