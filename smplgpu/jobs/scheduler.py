"""Streaming frames through the kernels: pack frames of many sequences into fixed-size
batches (a start/count table per batch), and overlap reading, computing and writing
with threads joined by bounded queues (backpressure keeps memory flat).

Peak memory, beside the sequences read ahead and the model, is about
    (queue_depth + 5 + 2 * lanes) * batch * n_verts * 3 * itemsize bytes
(batches of vertices waiting for the writer, one being handed to the writer lanes and
up to cache_job.LANE_BATCHES = 2 more that the lanes still write, up to two a lane held
by its writer's hash thread, one finished and one in flight on the device; on CUDA add
the two pinned staging slots of the same size)."""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Segment:
    """Frames start..start+count of sequence `seq` sit at rows offset..offset+count."""

    seq: int
    start: int
    count: int
    offset: int


@dataclass
class Batch:
    key: str  # which engine computes it
    pose: np.ndarray  # n × 3K
    betas: np.ndarray  # n × S
    trans: np.ndarray  # n × 3
    segments: list = field(default_factory=list)
    model: np.ndarray | None = None  # n int32: each frame's model in a multi-model engine

    @property
    def size(self) -> int:
        return self.pose.shape[0]


class FramePacker:
    """Fills fixed-size batches for one engine with frames from sequences in order; a
    sequence longer than the room left continues in the next batch. `mixed`: the
    engine has several models, and each frame's model index is packed with it."""

    def __init__(self, key, batch_size, pose_width, n_betas, mixed=False):
        self.key, self.batch_size = key, batch_size
        self.pose_width, self.n_betas, self.mixed = pose_width, n_betas, mixed
        self._new()

    def _new(self):
        b = self.batch_size
        self.batch = Batch(self.key, np.empty((b, self.pose_width), np.float32),
                           np.empty((b, self.n_betas), np.float32), np.empty((b, 3), np.float32),
                           model=np.empty(b, np.int32) if self.mixed else None)
        self.filled = 0

    def add(self, seq, pose, betas, trans, model=0):
        """Pack one sequence (pose T×3K, betas S <= n_betas, zeros after, trans T×3) of
        model index `model`; returns the batches filled."""
        full, start, total = [], 0, pose.shape[0]
        while start < total:
            n = min(total - start, self.batch_size - self.filled)
            rows = slice(self.filled, self.filled + n)
            self.batch.pose[rows] = pose[start:start + n]
            self.batch.betas[rows, :betas.shape[0]] = betas
            self.batch.betas[rows, betas.shape[0]:] = 0
            if self.mixed:
                self.batch.model[rows] = model
            self.batch.trans[rows] = trans[start:start + n]
            self.batch.segments.append(Segment(seq, start, n, self.filled))
            self.filled += n
            start += n
            if self.filled == self.batch_size:
                full.append(self.batch)
                self._new()
        return full

    def flush(self):
        """The partly filled batch, trimmed, or None."""
        if self.filled == 0:
            return None
        f, b = self.filled, self.batch
        out = Batch(self.key, b.pose[:f], b.betas[:f], b.trans[:f], b.segments,
                    None if b.model is None else b.model[:f])
        self._new()
        return out


class _Stage(threading.Thread):
    """A worker thread: takes items from `inbox`, hands results to `outbox`; the first
    exception stops the pipeline and is re-raised by `Pipeline.close`.

    With `overlap`, work(item) only starts the item and returns a callable that
    finishes it; the stage finishes each item after starting the next, so a device
    can copy one batch while it computes the next."""

    def __init__(self, name, work, inbox, outbox, pipeline, overlap=False):
        super().__init__(name=name, daemon=True)
        self.work, self.inbox, self.outbox, self.pipeline = work, inbox, outbox, pipeline
        self.overlap = overlap
        self.busy = 0.0

    def _put(self, item):
        """Hand on `item`, unless the pipeline has failed (then nobody may be reading)."""
        while self.outbox is not None:
            try:
                self.outbox.put(item, timeout=0.1)
                return
            except queue.Full:
                if self.pipeline.error is not None:
                    return

    def _timed(self, call, *args):
        """call(*args), its time added to `busy`: stage times count work, not waits on queues."""
        t0 = time.perf_counter()
        try:
            return call(*args)
        finally:
            self.busy += time.perf_counter() - t0

    def run(self):
        pending = None  # with overlap: the started item not yet finished
        while True:
            item = self.inbox.get()
            stop = item is None or self.pipeline.error is not None
            try:
                started = None if stop else self._timed(self.work, item)
                if self.overlap:
                    if pending is not None and self.pipeline.error is None:
                        self._put(self._timed(pending))
                    pending = started
                elif not stop:
                    self._put(started)
            except BaseException as e:  # noqa: BLE001 - handed to the main thread
                self.pipeline.error = e
                stop = True
            if stop:
                self._put(None)
                return


class Pipeline:
    """start(batch) -> finish() -> vertices runs on one thread (it owns the device; a
    batch is finished after the next one is started), consume(batch, vertices) on
    another (the writers); `submit` blocks when both queues are full."""

    def __init__(self, start, consume, queue_depth=2):
        self.error = None
        self.to_compute = queue.Queue(maxsize=queue_depth)
        self.to_write = queue.Queue(maxsize=queue_depth)

        def start_batch(batch):
            finish = start(batch)
            return lambda: (batch, finish())

        self.compute = _Stage("compute", start_batch, self.to_compute, self.to_write, self, overlap=True)
        self.write = _Stage("write", lambda bv: consume(*bv), self.to_write, None, self)
        self.compute.start()
        self.write.start()

    @staticmethod
    def drain(q):
        try:
            while True:
                q.get_nowait()
        except queue.Empty:
            pass

    def submit(self, batch):
        while self.error is None:
            try:
                self.to_compute.put(batch, timeout=0.1)
                return
            except queue.Full:
                continue
        raise self.error

    def close(self):
        """Wait for everything submitted; re-raise a stage's exception."""
        while True:
            try:
                self.to_compute.put(None, timeout=0.1)
                break
            except queue.Full:
                if self.error is not None:
                    self.drain(self.to_compute)
        self.compute.join()
        self.write.join()
        if self.error is not None:
            raise self.error

    def timings(self):
        return {"compute": self.compute.busy, "write": self.write.busy}
