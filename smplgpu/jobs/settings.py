"""What the settings of every job share: a base class with the checks several kinds
make (one message each), and the copy of the settings a worker of a distributed run
computes with."""
from __future__ import annotations

import abc
import dataclasses
import math

from ..formats.motion import FPS_RANGE, fps_in_range
from .distributed import check_ray_address
from .errors import JobError

MAX_WRITERS = 64
DEFAULT_RAY_TIMEOUT = 60.0  # seconds; Ray itself retries an unreachable address for minutes
MAX_RAY_TIMEOUT = 3600.0


class JobSettings(abc.ABC):
    """Base of CacheSettings, FitSettings and SynthSettings (dataclasses, each with
    `outdir`, `model`, `backend`, `device` and `progress`). `check` raises JobError
    naming the option, before anything is read or written."""

    @abc.abstractmethod
    def check(self) -> None:
        """JobError naming the first option out of range (see the class)."""

    @abc.abstractmethod
    def output_settings(self) -> dict:
        """What of the settings changes the bytes of the outputs (for the fingerprint)."""

    def on_worker(self, backend: str, device: str | None):
        """These settings as a worker of a distributed run computes with them: its own
        backend and device, no workers of its own, no progress bar."""
        return dataclasses.replace(self, backend=backend, device=device, ray=None, devices=(), progress=False)

    # --- checks shared by kinds -------------------------------------------------------

    @staticmethod
    def check_between(option: str, value, low, high) -> None:
        if not low <= value <= high:
            raise JobError(f"{option} must be between {low} and {high}, got {value}")

    @staticmethod
    def check_fps(fps) -> None:
        if not fps_in_range(fps):
            raise JobError(f"--fps must be a rate between {FPS_RANGE[0]:g} and {FPS_RANGE[1]:g}, got {fps}")

    def check_scale_out(self) -> None:
        """--writers, --devices against --device, and that a --ray cluster address
        answers within --ray-timeout (cache and synth), before the folder is touched."""
        self.check_between("--writers", self.writers, 1, MAX_WRITERS)
        if self.devices and self.device:
            raise JobError(f"--devices and --device exclude each other, got --device {self.device}")
        timeout = self.ray_timeout
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) \
                or not (math.isfinite(timeout) and 0 < timeout <= MAX_RAY_TIMEOUT):
            raise JobError(f"--ray-timeout must be more than 0 and at most {MAX_RAY_TIMEOUT:g} seconds, "
                           f"got {self.ray_timeout}")
        if self.ray:
            check_ray_address(self.ray, self.ray_timeout)

    def distributed(self) -> bool:
        """Whether units run on workers (--ray, --devices; cache and synth)."""
        return bool(getattr(self, "ray", None) or getattr(self, "devices", ()))
