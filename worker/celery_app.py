"""The worker's Celery app: ``celery -A autoragdoll.worker.celery_app worker``. Configured only from
:class:`autoragdoll.service.settings.Settings` (environment ``AUTORAGDOLL_*``)."""

from __future__ import annotations

import os
from typing import Any

from celery.signals import setup_logging

from autoragdoll.service import logs
from autoragdoll.service.queue import make_celery
from autoragdoll.service.settings import Settings
from autoragdoll.worker.lifeline import die_with_serve

die_with_serve()
MAIN_PID = os.getpid()  # the worker's main process (pool processes inherit the value)
settings = Settings()
app = make_celery(settings, main="autoragdoll-worker")
app.conf.include = ["autoragdoll.worker.tasks"]


@setup_logging.connect
def _structured_logs(loglevel: Any = None, **_: Any) -> None:
    """The worker logs as the service does (settings.log_format); Celery's own lines too.
    ``--loglevel`` wins over settings.log_level when given."""
    logs.configure(loglevel or settings.log_level, settings.log_format)
