"""The localization methods `loctool localize --method` offers: one explicit registry.

Adding a method: its module here (a ``METHOD`` = :class:`LocalizationMethod` with its run
function, map kinds and config sections), its config file in ``configs/``, its tests, and
its entry in ``METHODS`` below. The CLI's ``--method`` choices, its help and the map-kind
errors all come from this dict; the localize stage's config gets each method's sections.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..localization import LocalizationMethod, LocalizeRequest
from ..progress import Progress, no_progress
from ..results import StageResult
from . import ekf, grid, mcl, topological, triangulation

METHODS: dict[str, LocalizationMethod] = {m.name: m for m in (
    ekf.METHOD, triangulation.METHOD, grid.METHOD, mcl.METHOD, topological.METHOD)}


def localize(req: LocalizeRequest, method: str, cfg: Any, rng: np.random.Generator,
             progress: Progress = no_progress) -> StageResult:
    """Localize the request's log in its map with ``method`` (a key of METHODS)."""
    m = METHODS[method]
    m.check_map(req.map.kind, req.map.source)
    res = m.run(req, cfg, rng, progress)
    # every method says whether it localized (metrics.json's localized, localized_reason)
    assert isinstance(res.metrics.get("localized"), bool), method
    return res
