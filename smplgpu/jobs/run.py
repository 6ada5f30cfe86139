"""`run_job`: one job of any kind, in this order: check settings -> plan -> identity and
fingerprint -> filter done -> progress -> work until done -> summary -> close."""
from __future__ import annotations

import time

from . import fingerprint
from .distributed import start_pool
from .ledger import LocalLedger, until_done
from .plan import Plan


def run_job(kind):
    """Run `kind` (a JobKind); returns its summary (failures listed). With the
    settings' `ray` or `devices`, units run on workers (jobs.distributed)."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    s = kind.settings
    s.check()
    plan = Plan(kind)
    summary = plan.summary
    try:
        pool = start_pool(s.ray, s.devices, s.backend) if s.distributed() else None
        try:
            if pool is not None:
                identity, state = pool.identity(kind), None
            else:
                state = kind.prepare(plan.library)
                identity = fingerprint.compute_identity(kind.identity_engine(state))
            fp = fingerprint.job_fingerprint(kind.name, s.output_settings(), plan.library, identity)
            kind.begin(plan, fp)
            ledger = LocalLedger(plan.lock, plan.manifest, fp, lambda unit: plan.is_done(unit, fp))
            todo = [u for u in plan.units if not plan.is_done(u, fp)]
            summary.skipped += len(plan.units) - len(todo)
            bar = tqdm(total=sum(kind.progress(u) for u in todo), unit=kind.progress_unit,
                       unit_scale=kind.progress_scale, desc=kind.name, disable=None if s.progress else True,
                       dynamic_ncols=True)
            try:
                if pool is not None:
                    stages = pool.run(kind, plan, ledger, todo, bar)
                else:
                    stages = until_done(todo, lambda units: kind.work(units, ledger, state, bar, summary), ledger)
            finally:
                bar.close()
            summary.elsewhere += ledger.elsewhere
        finally:
            if pool is not None:
                pool.close()
    finally:
        plan.close()
    summary.seconds = time.perf_counter() - t0
    summary.stages = stages
    return summary
