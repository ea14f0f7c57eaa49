"""The data directory: made and checked writable, and locked by the one server using it."""

from __future__ import annotations

from pathlib import Path

from ..domain.errors import CurrentsError


class DirectoryInUse(CurrentsError):
    code, title = "directory-in-use", "Data directory in use"


class DirectoryUnusable(CurrentsError):
    code, title = "directory-unusable", "Data directory unusable"


def usable_directory(data_dir: Path) -> Path:
    """``data_dir``, made if missing and checked writable (a file created and removed in
    it); ``DirectoryUnusable`` naming the reason otherwise (read-only, not a folder, ...)."""
    import os
    import tempfile

    data_dir = Path(data_dir)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=data_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DirectoryUnusable(
            f"the data directory {str(data_dir)!r} cannot be written: "
            f"{exc.strerror or type(exc).__name__} (CURRENTS_DATA_DIR)"
        ) from None
    return data_dir


def lock_directory(data_dir: Path):
    """Take the data directory's lock (an flock on ``server.lock``, holding our pid), or
    raise DirectoryInUse naming the pid that holds it."""
    import fcntl
    import os

    usable_directory(data_dir)
    fh = open(data_dir / "server.lock", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        pid = fh.read().strip() or "unknown"
        fh.close()
        raise DirectoryInUse(
            f"the data directory {data_dir} is in use by another currents server (pid {pid}); "
            "one server per directory: scale out with Dask workers instead"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh
