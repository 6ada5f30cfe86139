"""What a job did, as every kind reports it: units skipped (complete from an earlier
run) or done by another job, failures (named), time; each kind adds its own counts."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class JobSummary:
    skipped: int = 0  # units complete from an earlier run
    elsewhere: int = 0  # units claimed and finished by another job sharing the folder
    failures: list = field(default_factory=list)  # (input or unit, reason)
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)  # seconds of work in each stage
    workers: dict = field(default_factory=dict)  # worker -> (progress, busy seconds), distributed runs

    @property
    def ok(self) -> bool:
        return not self.failures

    def merge(self, other: "JobSummary") -> None:
        """Add what another part of the job (a worker, a chunk) did."""
        self.elsewhere += other.elsewhere
        self.failures += other.failures
