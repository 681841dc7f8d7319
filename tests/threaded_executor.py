"""An executor that runs several units of a stage at once in threads of this process.

What the engine does with a backend's ``unit_concurrency()`` (issue 23: several units of an
I/O-bound stage side by side in one worker), built on the public ``Executor`` protocol only,
so the VLM annotator's tests and benchmark can run the real stage that way (``run_plan`` with
this executor) whether or not the engine already does.
"""

from __future__ import annotations

from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait

from focal_prep.engine.executors import Executor, UnitResult, UnitTask, execute_unit
from focal_prep.engine.stage import StageSpec


class ThreadedExecutor(Executor):
    """Up to ``threads[stage]`` units of a stage at once (other stages: 1)."""

    def __init__(self, threads: dict[str, int]) -> None:
        self.threads = threads
        self._pool = ThreadPoolExecutor(max_workers=sum(threads.values()) + 8, thread_name_prefix="unit")
        self._pending: dict[Future, str] = {}

    @classmethod
    def for_config(cls, config) -> "ThreadedExecutor":
        ann = config.stages.annotate
        return cls({"annotate": ann.unit_concurrency() if hasattr(ann, "unit_concurrency") else 1})

    def free_slots(self, spec: StageSpec) -> int:
        return self.threads.get(spec.name, 1) - sum(1 for s in self._pending.values() if s == spec.name)

    def submit(self, task: UnitTask) -> None:
        self._pending[self._pool.submit(execute_unit, task)] = task.spec.name

    def busy(self) -> bool:
        return bool(self._pending)

    def poll(self, timeout: float) -> list[UnitResult]:
        if not self._pending:
            return []
        done, _ = wait(list(self._pending), timeout=timeout, return_when=FIRST_COMPLETED)
        out = []
        for f in done:
            self._pending.pop(f)
            out.append(f.result())
        return out

    def stage_done(self, name: str) -> None:
        from focal_prep.engine.models import drop_stage_models

        drop_stage_models([name])

    def finish(self) -> None:
        self._pool.shutdown(wait=True)
