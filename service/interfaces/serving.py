"""``currents serve`` and ``currents worker``: the HTTP server's process (its start-up
checks, the guarded connections, HTTPS) and a Dask worker's."""

from __future__ import annotations

import sys
import threading
from pathlib import Path


def cmd_serve(args) -> int:
    import uvicorn

    from ..app import create_app
    from ..settings import Settings

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("data_dir", args.data_dir)) if v}
    settings = Settings(**overrides)
    from ..store.directory import lock_directory

    # unusable keys, a read-only or busy directory: one line now, before uvicorn starts
    app = create_app(settings)
    lock_directory(Path(settings.data_dir)).close()
    from ..api.http_protocol import guarded_protocol
    from ..api.security import tls_files

    certfile, keyfile = tls_files(settings)

    # the protocol bounds the connections (per client address, and all of them, making room
    # by closing stalled ones), so uvicorn's own cap, which 503s once stalled ones fill it, is off
    protocol = guarded_protocol(settings.header_timeout, settings.max_connections, settings.max_connections_per_client)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        timeout_keep_alive=5,
        http=protocol,
        ssl_certfile=certfile,
        ssl_keyfile=keyfile,
    )

    class Server(uvicorn.Server):
        """uvicorn's, telling the requests that wait for a job's end (``?wait=``) that it
        stops: its graceful shutdown waits for open requests, and they would hold it for
        their whole wait."""

        def handle_exit(self, sig, frame) -> None:
            ctx = getattr(app.state, "ctx", None)
            if ctx is not None:  # from a thread: the signal may have come while the loop held the lock
                threading.Thread(target=ctx.jobs.endings.close, daemon=True).start()
            super().handle_exit(sig, frame)

    Server(config).run()
    return 0


def cmd_worker(args) -> int:
    """A Dask worker with the engine preloaded: one Dask thread per process, PoCL using the
    cores (CURRENTS_POCL_THREADS / POCL_MAX_PTHREAD_COUNT to share them)."""
    import os

    cmd = [
        sys.executable,
        "-m",
        "distributed.cli.dask_worker",
        args.scheduler,
        "--nthreads",
        "1",
        "--nworkers",
        str(args.nworkers),
        "--preload",
        "service.jobs.cluster",
        "--no-dashboard",
    ]
    if args.name:
        cmd += ["--name", args.name]
    if args.host:
        cmd += ["--host", args.host]
    os.execv(sys.executable, cmd)
    return 0  # not reached
