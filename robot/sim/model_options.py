"""What a user who knows a simulated task adds to the default (``contact``) model.

The contact preset (:data:`phasemodels.config.PRESETS`) needs no task knowledge; a
mirror axis does, and only the valley has one: its two plates are symmetric about
the plane x = goal x, so ``mirror="x"`` makes them one phase. The research runs of
``experiments`` and the ``phasemodels demo`` pipeline (:mod:`robot.commands`) use these.
"""

from __future__ import annotations

from typing import Any

__all__ = ["task_options"]


def task_options(task: str) -> dict[str, Any]:
    """The options of :class:`phasemodels.InputDrivenARHMM` beyond the contact preset for ``task``:
    ``{"mirror": "x"}`` for the valley, none for the others."""
    return {"mirror": "x"} if task == "valley" else {}
