"""The worker's Celery app: ``celery -A autoragdoll.worker.celery_app worker``. Configured only from
:class:`autoragdoll.service.settings.Settings` (environment ``AUTORAGDOLL_*``)."""

from __future__ import annotations

from autoragdoll.service.queue import make_celery
from autoragdoll.service.settings import Settings

settings = Settings()
app = make_celery(settings, main="autoragdoll-worker")
app.conf.include = ["autoragdoll.worker.tasks"]
