"""An xdist scheduler that hands whole work units (a module, or modules that share fixtures and compiled
programs) to one worker each, and survives a worker that crashes.

It is xdist's LoadScopeScheduling with the unit chosen by a function, plus a fix for crashes. xdist's own
`remove_node` puts the crashed test back in the queue, so every replacement worker runs it again (in a
tiny project: nine crash reports for one test, until xdist's restart limit), and it offers work to a
replacement that has not finished collecting (KeyError, which xdist swallows). Two fresh-clone
`make test` runs and CI at 8e8730e sat idle after a crashed worker until they were killed. Here the
crashed test is reported failed once (by xdist) and not run again, the rest of its unit goes back to the
queue, and only nodes that have collected are offered work (a replacement gets its share once its
collection is in). A plain module, no jax, so a test can load it in a tiny pytest run.
"""

from __future__ import annotations

from typing import Callable

from xdist.scheduler import LoadScopeScheduling


class UnitScheduling(LoadScopeScheduling):
    """LoadScopeScheduling over `work_unit(nodeid)`, robust to a worker crash."""

    work_unit: Callable[[str], str] = staticmethod(lambda nodeid: nodeid.rsplit("::", 1)[0])  # xdist's

    def _split_scope(self, nodeid: str) -> str:
        return self.work_unit(nodeid)

    def _reschedule(self, node) -> None:
        if node not in self.registered_collections:   # a replacement still collecting
            return
        super()._reschedule(node)

    def remove_node(self, node) -> str | None:
        workload = self.assigned_work.pop(node)
        pending = [(scope, nodeid) for scope, unit in workload.items()
                   for nodeid, done in unit.items() if not done]
        if not pending:
            return None
        scope, crashitem = pending[0]          # the node runs its tests in the order they were sent
        workload[scope][crashitem] = True      # xdist reports it failed ("crashed while running")
        for scope, unit in workload.items():
            if not all(unit.values()):
                self.workqueue[scope] = unit
        for other in list(self.assigned_work):
            self._reschedule(other)
        return crashitem


def make_scheduler(config, log, work_unit: Callable[[str], str]) -> UnitScheduling:
    """The scheduler for `pytest_xdist_make_scheduler`, grouping tests by `work_unit`."""
    scheduler = UnitScheduling(config, log)
    scheduler.work_unit = work_unit
    return scheduler
