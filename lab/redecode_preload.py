"""Imported once by the forkserver of `sixaxis redecode`'s process pool (lab.redecode).

Importing it loads the decoder service and its compiled kernels (numba: compiled or
loaded from the on-disk cache, seconds), so the workers forked from the server start
with them in memory instead of paying that each (BENCHMARKS.md, "Offline re-decoding").
"""

from __future__ import annotations

import logging

from config.daemon import DaemonConfig
from sixaxis.decode import DecodeService

try:
    for _attitude in ("fused", "integrate"):
        _cfg = DaemonConfig()
        _cfg.decoder.attitude = _attitude
        DecodeService(_cfg).warm_up()
except Exception:  # only a head start: a worker loads what it needs itself
    logging.getLogger(__name__).exception("warming up the decoder's kernels failed")
