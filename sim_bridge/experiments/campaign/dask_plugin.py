"""The Dask worker plugin that carries a campaign's context (its own module: importing ``distributed`` costs
about a second, paid only by ``--engine dask``)."""

from __future__ import annotations

from distributed import WorkerPlugin

import sim_bridge.experiments.campaign.trial as _trial
from sim_bridge.experiments.campaign.trial import WorkerContext


class ContextPlugin(WorkerPlugin):
    """Installs a campaign's context on each worker as it starts, a worker restarted after a crash too
    (and removes it at teardown)."""

    idempotent = True

    def __init__(self, ctx: WorkerContext):
        self.ctx = ctx

    def setup(self, worker) -> None:
        _trial.install_context(self.ctx)

    def teardown(self, worker) -> None:
        _trial.remove_context(self.ctx.token)
