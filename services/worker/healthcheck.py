"""``python -m services.worker.healthcheck``: exit 0 while a worker on this host sends heartbeats.

Container health probe for worker images: Celery names workers ``<name>@<hostname>``; this looks for a
recent heartbeat (``JobStore.alive_workers``) of one whose host part is this machine's hostname.
"""

from __future__ import annotations

import socket
import sys


def main() -> int:
    """0 when a worker of this host is alive, 1 otherwise (also when Redis is unreachable)."""
    from services.settings import get_settings
    from services.store import JobStore

    host = socket.gethostname()
    try:
        alive = JobStore(get_settings()).alive_workers()
    except Exception as exc:  # Redis down: unhealthy, say why
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    mine = [name for name in alive if name.rsplit("@", 1)[-1] == host]
    print(f"{'healthy' if mine else 'unhealthy'}: live workers on {host}: {mine}")
    return 0 if mine else 1


if __name__ == "__main__":
    sys.exit(main())
