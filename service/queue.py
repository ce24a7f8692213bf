"""Celery configuration shared by the API (producer) and the worker, and the producer itself.

The API enqueues by task name only; it never imports the worker's task code.
"""

from __future__ import annotations

import logging
from typing import Any

from celery import Celery
from kombu.exceptions import OperationalError as BrokerUnreachable
from kombu.transport import sqlalchemy as kombu_sqla

from autoragdoll.service.settings import Settings

TASK_RUN_JOB = "autoragdoll.run_job"
TASK_DELIVER_WEBHOOK = "autoragdoll.deliver_webhook"
# Embedded (SQLite) broker poll period; the Redis transport blocks instead of polling.
SQLITE_POLL_INTERVAL_S = 0.05
PUBLISH_RETRIES = 3
BROKER_PING_TIMEOUT_S = 2.0
log = logging.getLogger("autoragdoll.service.queue")


class SqliteTransport(kombu_sqla.Transport):
    """kombu's SQLAlchemy transport, polling every 50 ms instead of every second (its
    transport options go to ``create_engine``, so the interval cannot be set there)."""

    polling_interval = SQLITE_POLL_INTERVAL_S


def _broker(settings: Settings) -> dict[str, Any]:
    """Broker URL, transport and transport options."""
    if not settings.embedded:
        return {"broker_url": settings.broker_url, "broker_transport_options": {
            "visibility_timeout": settings.visibility_timeout_s,
            "global_keyprefix": f"{settings.key_prefix}:broker:"}}
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return {"broker_url": settings.broker_url.removeprefix("sqla+"),
            "broker_transport": f"{__name__}:SqliteTransport", "broker_transport_options": {}}


def celery_config(settings: Settings) -> dict[str, Any]:
    """Every Celery setting, derived from :class:`Settings`."""
    return {
        **_broker(settings),
        "broker_connection_retry_on_startup": True,
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "task_ignore_result": True,
        "result_backend": None,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_soft_time_limit": settings.soft_time_limit_s,
        "task_time_limit": settings.hard_time_limit_s,
        "worker_max_tasks_per_child": settings.max_tasks_per_child,
        # A running job rides out a broker outage (the job store retries) and finishes; its
        # message is redelivered later and the rerun is a no-op on the finished record.
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "worker_enable_remote_control": not settings.embedded,
        "worker_send_task_events": False,
        "task_default_queue": settings.queue,
        "task_routes": {TASK_RUN_JOB: {"queue": settings.queue},
                        TASK_DELIVER_WEBHOOK: {"queue": settings.queue}},
        "task_publish_retry": True,
        "task_publish_retry_policy": {"max_retries": PUBLISH_RETRIES, "interval_start": 0.1,
                                      "interval_step": 0.5, "interval_max": 2.0},
    }


def make_celery(settings: Settings, main: str = "autoragdoll") -> Celery:
    """A Celery app configured from the settings (no tasks registered)."""
    app = Celery(main, set_as_current=False)
    app.conf.update(celery_config(settings))
    return app


class JobQueue:
    """Producer side of the queue: enqueue a job id by task name, check the broker."""

    def __init__(self, settings: Settings) -> None:
        self._settings = settings
        self._app = make_celery(settings, main="autoragdoll-api")

    def enqueue(self, job_id: str) -> None:
        """Publish one run of ``job_id`` (raises when the broker is unreachable)."""
        self._publish(TASK_RUN_JOB, job_id)

    def enqueue_webhook(self, job_id: str) -> None:
        """Publish the delivery of the job's final-state webhook."""
        self._publish(TASK_DELIVER_WEBHOOK, job_id)

    def _publish(self, task: str, job_id: str) -> None:
        """Send ``task`` once more on a fresh connection when the pooled producer's channel
        broke in a way kombu's own publish retry does not cover (seen on the SQLite
        transport: a channel closed under a publish raises AttributeError). Connection
        errors were already retried by kombu and are raised as they are. A message sent
        twice is harmless: a run of a job that is no longer queued is a no-op, and a second
        webhook task sends only to targets with no successful delivery yet."""
        try:
            self._app.send_task(task, args=[job_id], queue=self._settings.queue)
            return
        except BrokerUnreachable:  # kombu's retries are spent: the broker is down
            raise
        except Exception as exc:
            with self._app.connection_for_write() as conn:
                if isinstance(exc, tuple(conn.connection_errors)):
                    raise
                log.warning("publishing %s for job %s failed (%s: %s); retrying once on a "
                            "new connection", task, job_id, type(exc).__name__, exc,
                            extra={"job_id": job_id})
                self._app.send_task(task, args=[job_id], queue=self._settings.queue,
                                    connection=conn)

    def ping(self) -> None:
        """Raise when the broker cannot be reached."""
        with self._app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=BROKER_PING_TIMEOUT_S)
