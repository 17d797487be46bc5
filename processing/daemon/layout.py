"""The names of a daemon's OUT (docs/daemon.md), in one place: the daemon writes them, the operator
page (``processing.page``) reads them. Nothing else here, so the page imports no pipeline."""
from __future__ import annotations

STATE_DIR = ".lightrig-daemon"  # OUT's entries the daemon owns: no take may be called so
JOURNAL = "journal.jsonl"  # inside STATE_DIR
QUARANTINE = "quarantine"
EXPORTS = "exports"  # OUT/exports/<take>/<format>/: the profile's [export] formats of each update
LATEST, LATEST_JSON, STATUS = "latest", "latest.json", "status.json"
RESERVED = frozenset({QUARANTINE, EXPORTS, LATEST, LATEST_JSON, STATUS, STATE_DIR})
