"""Episode recorders: env listeners that see the twin only through ``twin.records``.

* :class:`McapRecorder` (``recorders.mcap_recorder``): one MCAP file per episode,
  Foxglove schemas plus the exact state needed to re-simulate;
* :class:`RerunRecorder` (``recorders.rerun_recorder``): a Rerun recording, to ``.rrd``
  and/or a live viewer.

``bordertwin.recording.attach_recorders`` wires them to an env and names the files;
``docs/recording.md`` describes the file contents.
"""

from recorders.mcap_recorder import EPOCH_NS, McapRecorder, sim_ns
from recorders.rerun_recorder import RerunRecorder

__all__ = ["EPOCH_NS", "McapRecorder", "RerunRecorder", "sim_ns"]
