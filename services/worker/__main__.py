"""``python -m services.worker [celery worker options]``: a tgvo worker configured from ``TGVO_*``.

Extra arguments go to ``celery worker`` (e.g. ``--concurrency 2 --pool solo -n gpu0@%h``). The queue and
log level come from the settings unless given. One GPU worker per GPU, with ``--concurrency 1``.
"""

from __future__ import annotations

import sys

from services.settings import get_settings
from services.worker.celery_app import create_celery_app


def main(argv: list[str] | None = None) -> None:
    """Start a Celery worker consuming the tgvo queue."""
    settings = get_settings()
    app = create_celery_app(settings, with_tasks=True)
    args = list(sys.argv[1:] if argv is None else argv)
    if not any(a in ("-Q", "--queues") or a.startswith("--queues=") for a in args):
        args += ["--queues", settings.queue]
    if not any(a in ("-l", "--loglevel") or a.startswith("--loglevel=") for a in args):
        args += ["--loglevel", settings.log_level]
    app.worker_main(["worker", *args])


if __name__ == "__main__":
    main()
