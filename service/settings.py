"""The one settings object: every option is an environment variable with the CURRENTS_ prefix."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

TILE_EVALUATIONS = 200_000_000  # kernel evaluations per matrix tile: a fraction of a second on a CPU


class Settings(BaseSettings):
    """Service configuration (docs/operations.md's table of CURRENTS_* variables)."""

    model_config = SettingsConfigDict(env_prefix="CURRENTS_", extra="ignore")

    data_dir: Path = Field(Path("./data"), description="where the SQLite store lives")
    host: str = Field("127.0.0.1", description="address `currents serve` binds to")
    port: int = Field(8000, ge=1, le=65535, description="port `currents serve` listens on")
    opencl_platform: str | None = Field(
        None, description="substring of the OpenCL platform name to use (default: PoCL, then any)"
    )
    opencl_device: str | None = Field(None, description="substring of the OpenCL device name to use")
    pocl_threads: int | None = Field(None, ge=1, description="worker threads of PoCL's CPU device (default: all cores)")
    kernel_cache: str | None = Field(
        None,
        description="folder of PoCL's built kernels (POCL_CACHE_DIR), kept across restarts; default: "
        "POCL_CACHE_DIR when set, else kernel-cache/ in the data directory; 'off': PoCL's own default",
    )
    warm_kernels: bool = Field(
        True,
        description="build, in the background at start-up, the kernels the stored shapes' default metrics "
        "and registrations need (the first request of a metric or a registration otherwise waits for its build; "
        "/health's kernels.warm_up says when they are done)",
    )
    tile_evaluations: int = Field(
        TILE_EVALUATIONS, ge=1000, description="kernel evaluations per matrix tile (one launch per metric term)"
    )
    job_workers: int = Field(
        3,
        ge=1,
        le=64,
        description="jobs run at once; registrations take at most all but one of them, so a matrix or "
        "distance never waits for a registration to end (the device is shared call by call)",
    )
    dask_scheduler: str | None = Field(
        None, description="Dask scheduler address (tcp://host:8786) for matrix tiles; default: in-process"
    )
    max_upload_mb: float = Field(64.0, gt=0, description="largest accepted upload, MiB")
    max_connections: int = Field(
        256,
        ge=1,
        description="open connections `currents serve` keeps; beyond, a new one replaces the oldest "
        "stalled one (503 when every one is in a request)",
    )
    max_connections_per_client: int = Field(
        128,
        ge=1,
        description="open connections of one client address (a new one beyond is answered 503); behind a "
        "proxy, every client has the proxy's address: raise it to CURRENTS_MAX_CONNECTIONS there",
    )
    max_pair_evaluations: float = Field(
        4e9, gt=0, description="largest distance /distances computes at once (kernel evaluations); beyond: a job"
    )
    max_registration_mb: float = Field(
        1024.0, gt=0, description="largest registration accepted, by its estimated peak memory, MiB (413 beyond)"
    )
    max_registration_evaluations: float = Field(
        1e13, gt=0, description="largest registration accepted, by its estimated kernel evaluations (413 beyond)"
    )
    max_matrix_cells: int = Field(
        4_000_000, ge=1, description="most entries (rows x columns) of one matrix job's result (413 beyond)"
    )
    max_jobs_per_owner: int = Field(
        64, ge=1, description="queued and running jobs one key (owner) may have at once (429 beyond)"
    )
    max_queued: int = Field(32, ge=1, description="distances waiting for the device before /distances answers 503")
    api_keys: str | None = Field(None, description="comma-separated API keys; with keys, every request needs one")
    api_keys_file: Path | None = Field(None, description="a file of SHA-256 hex digests of API keys, one a line")
    admin_keys: str | None = Field(None, description="comma-separated keys that see every owner's shapes and jobs")
    allowed_hosts: str = Field(
        "127.0.0.1,localhost,[::1]", description="Host headers answered (comma-separated names; * for any)"
    )
    cors_origins: str | None = Field(None, description="origins allowed to read answers from a browser (CORS)")
    header_timeout: float = Field(10.0, gt=0, description="seconds a connection has to send a request's headers")
    body_timeout: float = Field(30.0, gt=0, description="seconds a request's body may pause between two parts")
    store_timeout: float = Field(30.0, gt=0, description="seconds a store write waits for another writer's lock")
    max_store_mb: float | None = Field(None, gt=0, description="quota of the store on disk, MiB (507 beyond)")
    spectra_memory_mb: float = Field(
        2048.0,
        ge=0,
        description="memory, MiB, for the spectral path's coefficients of the shapes used most recently (all "
        "are kept in the store; a query among a database reads them from memory)",
    )
    tls_cert: Path | None = Field(
        None, description="PEM certificate chain `currents serve` answers HTTPS with (with CURRENTS_TLS_KEY)"
    )
    tls_key: Path | None = Field(None, description="PEM private key of CURRENTS_TLS_CERT")
    max_elements: int = Field(
        2_000_000, ge=1, description="most faces (edges) or vertices of one shape, after parsing and instancing"
    )

    def apply_pocl_environment(self, beside_store: bool = False) -> None:
        """Pass the PoCL thread count and kernel cache on (PoCL reads them once, when its
        device is created). Threads: CURRENTS_POCL_THREADS if set, else an explicit
        POCL_MAX_PTHREAD_COUNT, else the CPU allowance of the process (a container's quota or
        CPU set) when it is below the machine's core count. Cache: ``kernel_cache_dir(beside_store)``
        (the server's is beside its store; the CLI and the Python API keep PoCL's unless
        told)."""
        cache = self.kernel_cache_dir(beside_store)
        if cache is not None:
            try:
                cache.mkdir(parents=True, exist_ok=True)
            except OSError:  # unwritable: PoCL keeps its own cache; a store there says why itself
                pass
            else:
                os.environ["POCL_CACHE_DIR"] = str(cache)
        if self.pocl_threads is not None:
            os.environ["POCL_MAX_PTHREAD_COUNT"] = str(self.pocl_threads)
        elif "POCL_MAX_PTHREAD_COUNT" not in os.environ:
            allowed = cpu_allowance()
            if allowed is not None and allowed < (os.cpu_count() or allowed):
                os.environ["POCL_MAX_PTHREAD_COUNT"] = str(allowed)

    def kernel_cache_dir(self, beside_store: bool = False) -> Path | None:
        """Where PoCL keeps built kernels: CURRENTS_KERNEL_CACHE, else POCL_CACHE_DIR when
        set, else (``beside_store``) ``<data_dir>/kernel-cache``, so that a restarted server
        or a recreated container finds the kernels it built; None: PoCL's default."""
        if self.kernel_cache is not None:
            return None if self.kernel_cache.strip().lower() == "off" else Path(self.kernel_cache)
        if os.environ.get("POCL_CACHE_DIR"):
            return Path(os.environ["POCL_CACHE_DIR"])
        return self.data_dir / "kernel-cache" if beside_store else None


def cpu_allowance(cgroup_root: Path = Path("/sys/fs/cgroup")) -> int | None:
    """Cores this process may use: the CFS quota (cgroup v2 ``cpu.max`` or v1
    ``cpu.cfs_quota_us``), rounded up, and the CPU affinity set; None when unlimited."""
    limits = []
    try:
        limits.append(len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        pass
    quota: int | None = None
    period: int | None = None
    try:
        q, p = (cgroup_root / "cpu.max").read_text().split()[:2]
        if q != "max":
            quota, period = int(q), int(p)
    except (OSError, ValueError):
        try:
            q1 = int((cgroup_root / "cpu" / "cpu.cfs_quota_us").read_text())
            p1 = int((cgroup_root / "cpu" / "cpu.cfs_period_us").read_text())
            if q1 > 0:
                quota, period = q1, p1
        except (OSError, ValueError):
            pass
    if quota and period:
        limits.append(max(1, -(-quota // period)))
    return min(limits) if limits else None
