"""Rerun recordings of a swarm run, and matplotlib figures of the experiments.

``viz`` is the only package that imports ``rerun``. It takes plain numpy arrays
and imports nothing of ours but ``swarmloc.errors``.

- :class:`SwarmRecorder` (:mod:`viz.recording`): one ``log_round`` per polling
  round to an ``.rrd`` file and/or a live viewer.
- :mod:`viz.paths`: timelines, entity tree, metric naming.
- :func:`default_blueprint` (:mod:`viz.blueprint`): the viewer layout.
- :mod:`viz.live`: native-viewer spawn and web-viewer serving.
- :mod:`viz.rrd`: a ``.rrd``'s footer written at close; verify / summarize it through the ``rerun`` CLI.
- :mod:`viz.figures`: PNG figures (imported on demand: ``from viz import figures``).
"""

from __future__ import annotations

from viz.blueprint import default_blueprint
from viz.live import LiveStatus
from viz.recording import (
    UNCLUSTERED_CLASS_ID,
    MeasuredLinks,
    SwarmRecorder,
    cluster_class_ids,
    measured_links,
)

__all__ = [
    "UNCLUSTERED_CLASS_ID",
    "LiveStatus",
    "MeasuredLinks",
    "SwarmRecorder",
    "cluster_class_ids",
    "default_blueprint",
    "measured_links",
]
