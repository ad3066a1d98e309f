"""swarmloc: relative localization of a UAV swarm without GNSS.

The product is split into the top-level packages ``otfs``, ``localization``, ``viz``,
``scenarios``, ``mavlink_bridge`` and ``swarmapp`` (docs/architecture.md). This small
package sits below all of them and holds only what every layer shares: the version,
the exceptions (:mod:`swarmloc.errors`), the validators (:mod:`swarmloc.validate`) and
what an entry point sets once: one BLAS thread, default SIGINT (:mod:`swarmloc.entry`).
"""

from __future__ import annotations

from swarmloc.errors import SwarmlocError

__version__ = "0.1.0"
__all__ = ["SwarmlocError", "__version__"]
