"""How a job fails: the whole job with one line (JobError), or one input, named
(InputFailed), and the one line a full disk stops it with."""
from __future__ import annotations

from ..core.atomic import disk_full_kind
from .files import free_bytes


class JobError(ValueError):
    """Stops the whole job; the message is the one line the command prints."""


class InputFailed(Exception):
    """One input's failure: the job records (path, reason) and goes on."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


def disk_full_message(outdir, e, still_to_write: int | None = None) -> str:
    """The one line a job stops with on a full disk (or past a file-size limit), with
    the bytes of the outputs not yet in place where the kind can estimate them."""
    what = disk_full_kind(e)
    need = ""
    if still_to_write is not None:
        need = f", the outputs still to write need about {still_to_write / 2**20:.0f} MiB"
    return (f"{what} while writing under {outdir}: {free_bytes(outdir) / 2**20:.0f} MiB free{need}; "
            "this job's temporaries are removed and a rerun finishes the rest")


def os_reason(e) -> str:
    """An OS error as a failed input's reason: its text and the file it names."""
    if isinstance(e, OSError) and e.strerror:
        return f"{e.strerror}" + (f" ({e.filename})" if e.filename else "")
    return str(e)
