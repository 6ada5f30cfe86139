"""Units of a job on workers: Ray actors on a cluster (`--ray`), or one process per
device of this host (`--devices`). The driver plans (discovery, manifest, locks) and
alone appends the manifest as workers report finished units; each worker keeps its
engines and uploaded models between units and writes into the shared output folder
through the same temporary + rename path as a local run, under the driver job's id (so
a dead driver's temporaries are recognised and removed by the next job). Units are
deterministic: outputs equal a local run's for an equal fingerprint."""
from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import dataclasses
import multiprocessing
import os
import time

from ..formats.motion import estimate_frames
from .cache import JobError, _Job, _stream, until_done
from .fingerprint import compute_identity
from .library import ModelLibrary

# Work handed to a worker at once: enough frames for a few kernel batches, so batches
# stay full and the driver hears back often.
CHUNK_BATCHES = 4
# Synth shards handed to a worker at once: several, so that the worker writes one while
# it makes the next (one shard a call left its device idle while it wrote: half the
# local rate on an H100).
SHARDS_PER_CALL = 8


class _WorkerLedger:
    """A worker's side of the ledger: the driver claimed the units and recorded them as
    being written; the records of finished units go back to it."""

    def __init__(self, job_id: str, replaceable, trust_all: bool):
        self.job_id, self.replaceable, self.trust_all, self.records = job_id, set(replaceable), trust_all, []

    def claim(self, unit):
        return "ok"

    def release(self, unit):
        pass

    def may_replace(self, rel):
        return self.trust_all or rel in self.replaceable

    def recorded(self, rel):
        return None

    def record(self, rel, **record):
        if record.get("state") != "writing":  # the driver recorded that before handing the unit out
            self.records.append((rel, record))


class _Count:
    """The progress bar a worker has: a frame count the driver reads back."""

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
        self._libraries, self._engines, self._makers = {}, {}, {}

    def _settings(self, s):
        return dataclasses.replace(s, backend=self.backend, device=self.device, ray=None, devices=(),
                                   progress=False)

    def _library(self, spec):
        if spec not in self._libraries:
            self._libraries[spec] = ModelLibrary(spec)
        return self._libraries[spec]

    def identity(self, s) -> dict:
        """What this worker computes with, for the job's fingerprint."""
        from ..engine import Engine
        first = self._library(s.model).choose("neutral", "smpl")
        key = (s.model, first.key, s.precision)
        if key not in self._engines:
            self._engines[key] = Engine(first.model, backend=self.backend, device=self.device,
                                        precision=s.precision)
        return compute_identity(self._engines[key])

    def pid(self) -> int:
        return os.getpid()

    def cache(self, s, outdir, fp, job_id, units, replaceable, trust_all):
        """Run `units` of a cache job; returns the summary, the records and stage times."""
        s = self._settings(s)
        ledger = _WorkerLedger(job_id, replaceable, trust_all)
        engines = self._engines.setdefault(("cache", s.model, s.precision), {})
        job = _Job(s, outdir, self._library(s.model), fp, ledger, _Count(), engines)
        t0 = time.perf_counter()
        stages = _stream(job, units)
        return {"summary": job.summary, "records": ledger.records, "stages": stages,
                "busy": time.perf_counter() - t0, "worker": f"{os.uname().nodename}:{os.getpid()}"}

    def synth(self, s, outdir, job_id, shards) -> dict:
        """Make and write `shards` ((index, may_replace) each) as a local run does, the
        next made while the last is written; returns {index: its manifest record}."""
        from .synth import WriterPool, _Shards, make_shards
        s = self._settings(s)
        key = dataclasses.astuple(dataclasses.replace(s, outdir="", count=0))
        if key not in self._makers:
            self._makers[key] = _Shards(s, self._library(s.model))
        records = {}
        writers = WriterPool(s.writers, records.__setitem__)
        try:
            make_shards(self._makers[key], writers, outdir, job_id, shards)
            writers.drain()
        finally:
            writers.close()
        return records


# --- pools ----------------------------------------------------------------------------

class _Pool:
    """Hands chunks of units to workers, keeping each busy; subclasses say how a call
    reaches a worker."""

    workers: list

    def identity(self, s, first) -> dict:
        identities = self._gather([(w, "identity", (s,)) for w in self.workers])
        if any(i != identities[0] for i in identities):
            raise JobError("the workers compute with different backends, devices or versions "
                           f"({identities}); outputs would differ: give them one kind of device")
        return identities[0]

    def run_cache(self, plan, ledger, todo, bar) -> dict:
        """Every unit in `todo` through the workers; the driver records what they report."""
        s = plan.s
        summary = plan.summary

        def chunked(units):
            chunks, chunk, frames = [], [], 0
            for unit in units:
                chunk.append(unit)
                frames += max(1, estimate_frames(unit.path, s.fps))
                if frames >= CHUNK_BATCHES * s.batch:
                    chunks.append(chunk)
                    chunk, frames = [], 0
            return chunks + ([chunk] if chunk else [])

        stages: dict = {}
        busy = []

        def call(chunk):
            mine = []
            for unit in chunk:
                claim = ledger.claim(unit)
                if claim == "ok":
                    ledger.record(unit.rel, output=unit.rel, state="writing", job_id=ledger.job_id)
                    mine.append(unit)
                elif claim == "busy":
                    busy.append(unit)
                else:
                    summary.elsewhere += 1
            if not mine:
                return None
            # what the worker may replace: its units' outputs and topology files of the project
            folders = {os.path.dirname(u.rel) for u in mine}
            replaceable = [u.rel for u in mine] + [rel for rel, e in plan.manifest.entries.items()
                                                   if e.get("kind") == "topology" and os.path.dirname(rel) in folders]
            return "cache", (s, plan.outdir, ledger.fp, ledger.job_id, mine, replaceable, plan.manifest.damaged > 0)

        def done(chunk, result):
            for rel, record in result["records"]:
                ledger.record(rel, **record)
            for unit in chunk:
                ledger.release(unit)
            summary.merge(result["summary"])
            frames_done = result["summary"].frames
            bar.update(frames_done)
            name = result["worker"]
            have = summary.workers.get(name, (0, 0.0))
            summary.workers[name] = (have[0] + frames_done, have[1] + result["busy"])
            for k, v in result["stages"].items():
                stages[k] = stages.get(k, 0.0) + v

        until_done(todo, lambda units: self._feed(chunked(units), call, done) or {}, lambda: busy)
        return {f"{k.split(' (')[0]} (summed over workers)": v for k, v in stages.items()}

    def run_synth(self, s, outdir, job_id, todo, claim, may_replace, finished) -> None:
        """Shards in calls of SHARDS_PER_CALL, each claimed as its call goes out."""
        def call(chunk):
            shards = [(i, may_replace(i)) for i in chunk if claim(i)]
            return ("synth", (s, outdir, job_id, shards)) if shards else None

        def done(chunk, records):
            for i, record in records.items():
                finished(i, record)

        todo = list(todo)
        calls = [todo[k:k + SHARDS_PER_CALL] for k in range(0, len(todo), SHARDS_PER_CALL)]
        self._feed(calls, call, done)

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
            raise ImportError("--ray needs Ray: pip install 'smplgpu[ray]'") from None
        self.ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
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


def start_pool(ray: str | None, devices, backend: str) -> _Pool:
    if ray and devices:
        raise JobError("--ray and --devices exclude each other: on a cluster, Ray places the workers")
    if ray:
        return RayPool(ray, backend)
    if backend == "auto":
        raise JobError("--devices needs --backend (warp, opencl or numpy): each device gets a worker of it")
    return DevicePool(expand_devices(devices), backend)
