"""Where a job claims its units and records them: one claim loop for every kind.

A unit is claimed just before its work starts: "ok" (this job does it now), "busy"
(another live job holds it: tried again once the rest is done) or "elsewhere" (another
job finished it meanwhile). `LocalLedger` claims with the folder's locks and records in
its manifest; `WorkerLedger` is a worker's side of a distributed run, whose driver
claimed the units and appends the records the worker sends back."""
from __future__ import annotations

import abc
import os
import threading
import time

from .commit import is_ours


class Ledger(abc.ABC):
    """The protocol: claim, release, may_replace, recorded, record; `take`, the one
    claim loop's step, which keeps the units to try again (`busy`) and counts those
    another job did (`elsewhere`); and `redo`, for a unit whose input changed while it
    was read. Safe on several threads at once."""

    def __init__(self, outdir: str, job: str, job_id: str, fp: str):
        self.outdir, self.job, self.job_id, self.fp = outdir, job, job_id, fp
        self.mutex = threading.Lock()
        self.busy: list = []  # units another live job held when this one came to them
        self.elsewhere = 0
        self.redone: set = set()  # units redone once because their input changed

    @abc.abstractmethod
    def claim(self, unit) -> str:
        """Returns "ok" (this job does `unit` now), "busy" (a live job holds it) or "elsewhere"
        (another job finished it)."""

    @abc.abstractmethod
    def release(self, unit) -> None:
        """Give `unit` back (done, failed or left)."""

    def may_replace(self, rel: str, path: str | None = None) -> bool:
        """Whether what is at output `rel` (at `path`; default OUTDIR/rel) is a project
        output this job may replace: the one rule (commit.is_ours) over the record of
        `rel`, the same for a local job and a worker of a distributed one."""
        return is_ours(self.recorded(rel), path or os.path.join(self.outdir, rel))

    @abc.abstractmethod
    def recorded(self, rel: str):
        """The manifest's record of output `rel`, or None."""

    @abc.abstractmethod
    def record(self, rel: str, **record) -> None:
        """Append `record` for output `rel` to the manifest (a worker: hand it to the driver)."""

    def take(self, unit) -> bool:
        """Claim `unit`: True if it is this job's to do now."""
        claim = self.claim(unit)
        if claim != "ok":
            with self.mutex:
                if claim == "busy":
                    self.busy.append(unit)
                else:
                    self.elsewhere += 1
        return claim == "ok"

    def redo(self, unit) -> bool:
        """Queue `unit` (still claimed) to be done again in this run, once: True if it
        is, False if it was redone already (its input keeps changing)."""
        with self.mutex:
            if unit.rel in self.redone:
                return False
            self.redone.add(unit.rel)
            self.busy.append(unit)
            return True


class LocalLedger(Ledger):
    """A job on this machine: the folder's locks (`lock`, a JobLock) and its manifest,
    shared with other jobs on the folder; `is_done(unit)` is the plan's resume check."""

    def __init__(self, lock, manifest, fp: str = "", is_done=lambda unit: False):
        super().__init__(lock.outdir, manifest.job, lock.id, fp)
        self.lock, self.manifest, self.is_done = lock, manifest, is_done

    def claim(self, unit) -> str:
        with self.mutex:
            if not self.lock.claim(unit.rel):
                return "busy"
            self.manifest.refresh()
            if self.is_done(unit):
                self.lock.release(unit.rel)
                return "elsewhere"
            return "ok"

    def release(self, unit) -> None:
        with self.mutex:
            self.lock.release(unit.rel)

    def recorded(self, rel: str):
        with self.mutex:
            return self.manifest.get(rel)

    def record(self, rel: str, **record) -> None:
        with self.mutex:
            self.manifest.append(rel, **record)


class WorkerLedger(Ledger):
    """A worker's side: the driver claimed the units (and recorded them as being
    written) and sent the manifest's records of the outputs they may touch (`entries`:
    what they make ours is decided by the same rule as a local job's, a damaged
    manifest or not); the records of finished units go back to it (`records`)."""

    def __init__(self, outdir: str, job: str, job_id: str, fp: str, entries: dict):
        super().__init__(outdir, job, job_id, fp)
        self.entries, self.records = entries, []

    def claim(self, unit) -> str:
        return "ok"

    def release(self, unit) -> None:
        pass

    def recorded(self, rel: str):
        return self.entries.get(rel)

    def record(self, rel: str, **record) -> None:
        if record.get("state") != "writing":  # the driver recorded that before handing the unit out
            self.records.append((rel, record))


def until_done(units, work, ledger: Ledger, poll=0.2) -> dict:
    """work(units), then again for those another live job held (ledger.busy), until
    none is left: each ends done by this job or by the other, or is taken over when the
    other dies (its lock frees). No lock is held while waiting, so two jobs that wait on
    each other's units cannot deadlock. Returns the stage times, summed."""
    stages: dict = {}
    while units:
        ledger.busy.clear()
        for k, v in (work(units) or {}).items():
            stages[k] = stages.get(k, 0.0) + v
        units = list(ledger.busy)
        if units:
            time.sleep(poll)
    return stages
