"""Reading recordings back: replay to Rerun, verify by re-simulation, audit.

* :func:`read_recording` (``replay.reader``): decode an episode MCAP, recovering the
  complete chunks of a truncated one, with its integrity problems (``replay.integrity``);
* :func:`replay_to_rerun` (``replay.to_rerun``): rebuild the Rerun recording from the
  MCAP alone;
* :func:`verify` (``replay.verify``): check integrity, re-simulate from the metadata and
  recorded actions and compare every recorded message exactly;
* :func:`audit` / :func:`format_audit` (``replay.audit``): event timeline, summary and
  integrity problems.

``replay`` reads files; it uses ``twin`` only to re-simulate.
"""

from replay.audit import audit, format_audit
from replay.reader import Recording, RecordingError, read_recording, scan
from replay.to_rerun import replay_to_rerun
from replay.verify import Divergence, VerifyResult, verify, verify_recording

__all__ = ["Divergence", "Recording", "RecordingError", "VerifyResult", "audit", "format_audit",
           "read_recording", "replay_to_rerun", "scan", "verify", "verify_recording"]
