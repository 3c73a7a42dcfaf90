"""Episode recorders: env listeners that see the twin only through ``twin.records``.

* :class:`McapRecorder` (``recorders.mcap_recorder``): one MCAP file per episode,
  Foxglove schemas plus the exact state needed to re-simulate, per-channel sequence numbers
  and an episode-end record with a digest (``recorders.integrity``);
* :class:`RerunRecorder` (``recorders.rerun_recorder``): a Rerun recording, to ``.rrd``
  and/or a live viewer.

* :func:`attach_recorders` / :func:`close_recorders` (``recorders.session``): wire them
  to an env under named files, and finish them; :class:`RecorderError` when they cannot start.

``docs/recording.md`` describes the file contents.
"""

from recorders.mcap_recorder import EPOCH_NS, McapRecorder, sim_ns
from recorders.rerun_recorder import HEATMAP_EVERY, RerunRecorder
from recorders.session import RecorderError, attach_recorders, close_recorders

__all__ = ["EPOCH_NS", "HEATMAP_EVERY", "McapRecorder", "RecorderError", "RerunRecorder", "attach_recorders",
           "close_recorders", "sim_ns"]
