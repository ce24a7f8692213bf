"""The worker's Celery app: ``celery -A autoragdoll.worker.celery_app worker``. Configured only from
:class:`autoragdoll.service.settings.Settings` (environment ``AUTORAGDOLL_*``)."""

from __future__ import annotations

import os

from autoragdoll.service.queue import make_celery
from autoragdoll.service.settings import Settings
from autoragdoll.worker.lifeline import die_with_serve

die_with_serve()
MAIN_PID = os.getpid()  # the worker's main process (pool processes inherit the value)
settings = Settings()
app = make_celery(settings, main="autoragdoll-worker")
app.conf.include = ["autoragdoll.worker.tasks"]
