"""The recorder wired into ``layup run`` as its runner will wire it, for tests and try-outs.

The runner's ``execute`` is to call ``Recorder(run_dir, picture).install(manager)`` before
``manager.run()`` and ``close()`` after; until it does, this patches the same two calls in.
"""

from __future__ import annotations

import contextlib

from cell.report.recorder import Recorder


@contextlib.contextmanager
def recording(run_dir, frames: bool = True):
    """Within the block, an in-process ``layup run`` records telemetry (and frames)."""
    from cell.commands import runner
    from cell.execution.manager import ExecutionManager

    cells = []
    init, run = runner.InProcessCell.__init__, ExecutionManager.run

    def init_and_keep(self, *a, **kw):
        init(self, *a, **kw)
        cells.append(self)

    def run_recorded(self):
        emu = cells[-1]
        picture = (lambda: emu.call("picture", 480, 360)) if frames else None
        rec = Recorder(run_dir, picture).install(self)
        try:
            return run(self)
        finally:
            rec.close()

    runner.InProcessCell.__init__ = init_and_keep
    ExecutionManager.run = run_recorded
    try:
        yield
    finally:
        runner.InProcessCell.__init__ = init
        ExecutionManager.run = run
