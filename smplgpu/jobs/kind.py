"""What a kind of job (cache, fit, synth) implements; `jobs.run.run_job` does the rest
(settings, plan, fingerprint, resume, progress, claims, summary) the same for every
kind, locally or on the workers of a distributed run."""
from __future__ import annotations

import abc
import copy


class JobKind(abc.ABC):
    """A kind: its `name` (the command, the manifest's job), its settings (a
    JobSettings), and its abstract methods: `discover`, `output_name`, `count_frames`,
    `prepare` (a worker's state: engines, models), `work(units, ledger, state, bar,
    summary)`, `identity_engine` and `new_summary`.
    The rest has defaults a kind may override. A kind is pickled to the workers of a
    distributed run: it holds settings and names, never open files or devices."""

    name = ""
    reads_inputs = True  # units are made from input files (cache, fit), not from settings alone
    marks_writing = True  # see commit.commit
    progress_unit, progress_scale = "frame", True

    def __init__(self, settings, specs=(), verify: bool | None = None):
        self.settings, self.specs = settings, list(specs)
        self.verify = settings.verify if verify is None else verify  # resume hashes finished outputs

    # --- what a kind implements ------------------------------------------------------

    @abc.abstractmethod
    def discover(self) -> list:
        """(real path, real root, path relative to root) of each input, before the
        output folder is touched; a unit made from settings alone has no real path."""

    @abc.abstractmethod
    def output_name(self, rel: str) -> str:
        """The output (relative to -o) of the input at `rel`."""

    @abc.abstractmethod
    def count_frames(self, path: str) -> int | None:
        """A finished output's frame count, for the resume check (None: not checked)."""

    @abc.abstractmethod
    def prepare(self, library):
        """The state a worker keeps between calls of `work` (engines, models)."""

    @abc.abstractmethod
    def work(self, units, ledger, state, bar, summary) -> dict:
        """Claim (ledger.take) and do `units`, commit each output (jobs.commit) and add
        to `summary`; returns the seconds spent in each stage."""

    @abc.abstractmethod
    def identity_engine(self, state):
        """The engine whose compute identity goes into the fingerprint."""

    # --- defaults -------------------------------------------------------------------

    def companions_intact(self, plan, unit, entry) -> bool:
        """Whether the files a done unit's output needs beside it are still as recorded
        (cache: the topology of point-only formats); anything else redoes the unit."""
        return True

    def begin(self, plan, fp: str) -> None:
        """Checks of the planned job against this machine and the folder's records,
        before any unit is claimed."""

    def progress(self, unit) -> int:
        """What the progress bar counts of `unit`."""
        return 1

    def chunk_size(self) -> int:
        """Progress (see `progress`) handed to a worker of a distributed run at once."""
        return 1

    @abc.abstractmethod
    def new_summary(self):
        """The kind's summary (a JobSummary) for a new run."""

    def on_worker(self, backend: str, device: str | None) -> "JobKind":
        """This kind as a worker of a distributed run runs it (its own device)."""
        kind = copy.copy(self)
        kind.settings = self.settings.on_worker(backend, device)
        return kind

    def worker_key(self):
        """What a worker's state (`prepare`) depends on: calls with equal keys share it."""
        return (self.name, self.settings.model, getattr(self.settings, "precision", None))
