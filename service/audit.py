"""The audit log: one JSON line per job state change on the ``autoragdoll.audit`` logger.

Each line names the job, its tenant, the API key id that caused the change (never the key),
the client address, the old and new state and who acted (``api`` or ``worker``). Changes the
worker makes carry the submitter's key id and address, since they follow from that request.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from datetime import UTC, datetime

from autoragdoll.service.jobstore import JobRecord

log = logging.getLogger("autoragdoll.audit")


def ensure_visible() -> None:
    """Make sure audit lines reach stderr at INFO even where logging was never configured."""
    log.setLevel(logging.INFO)
    if not log.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)


def job_changed(job: JobRecord, *, before: str | None, actor: str, key_id: str | None = None,
                client: str | None = None, now: float | None = None) -> None:
    """Log one state change of ``job`` (now in ``job.status``; ``before`` None = created,
    ``job.status`` "deleted" when the record was removed)."""
    moment = time.time() if now is None else now
    line = {
        "audit": "job.state", "at": datetime.fromtimestamp(moment, tz=UTC).isoformat(),
        "job": job.id, "tenant": job.tenant, "from": before, "to": job.status, "actor": actor,
        "key_id": job.key_id if key_id is None else key_id,
        "client": job.client if client is None else client,
    }
    log.info(json.dumps(line, sort_keys=True))
