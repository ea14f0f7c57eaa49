"""The store's jobs: their records, progress, finished tiles and results (SQLite tables
``jobs`` and ``tiles``), for ``store.Store``, whose connection and space-freeing deletes
they use."""

from __future__ import annotations

import json
import sqlite3
import time

import numpy as np

from .codecs import _array, _blob, _now


class JobRecords:
    """Jobs, tiles and results; mixed into ``Store`` (``_conn``, ``_freeing``)."""

    def _conn(self) -> sqlite3.Connection:  # pragma: no cover - Store's
        raise NotImplementedError

    def _freeing(self, write):  # pragma: no cover - Store's
        raise NotImplementedError

    def create_job(
        self,
        job_id: str,
        metric_key: str,
        rows: list[str],
        columns: list[str] | None,
        total_pairs: int,
        tile_evaluations: int,
        kind: str = "matrix",
        params: dict | None = None,
        owner: str = "",
    ) -> None:
        now = _now()
        conn = self._conn()
        with conn:
            conn.execute(
                "INSERT INTO jobs (id, status, metric_key, rows, columns, total_pairs, tile_evaluations,"
                " created_at, updated_at, kind, params, owner) VALUES (?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    metric_key,
                    json.dumps(rows),
                    None if columns is None else json.dumps(columns),
                    total_pairs,
                    tile_evaluations,
                    now,
                    now,
                    kind,
                    None if params is None else json.dumps(params),
                    owner,
                ),
            )

    def put_answer(self, job_id: str, answer: dict) -> None:
        """Keep a distance job's answer (JSON) and mark it succeeded."""
        conn = self._conn()
        with conn:
            conn.execute(
                "UPDATE jobs SET result = ?, status = 'succeeded', updated_at = ?,"
                " done_pairs = CASE WHEN kind = 'registration' THEN done_pairs ELSE total_pairs END"
                " WHERE id = ? AND status IN ('queued', 'running')",
                (json.dumps(answer).encode(), _now(), job_id),
            )

    def job_answer(self, job_id: str) -> dict | None:
        row = self._conn().execute("SELECT result FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None or row["result"] is None else json.loads(row["result"])

    _JOB_COLUMNS = (
        "id, status, metric_key, rows, columns, total_pairs, done_pairs, tile_evaluations, error,"
        " created_at, updated_at, run_started_at, run_start_pairs, kind, params, owner, progress"
    )

    @staticmethod
    def _job(row: sqlite3.Row) -> dict:
        job = dict(row)
        job["params"] = json.loads(job["params"]) if job.get("params") else {}
        job["progress"] = json.loads(job["progress"]) if job.get("progress") else None
        job["rows"] = json.loads(job["rows"])
        job["columns"] = None if job["columns"] is None else json.loads(job["columns"])
        return job

    def get_job(self, job_id: str, owner: str | None = None) -> dict | None:
        """The job (None when unknown, or not ``owner``'s when an owner is given)."""
        row = self._conn().execute(f"SELECT {self._JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None or (owner is not None and row["owner"] != owner):
            return None
        return self._job(row)

    def list_jobs(
        self, limit: int = 100, cursor: int | None = None, status: str | None = None, owner: str | None = None
    ) -> tuple[list[dict], int | None]:
        """Jobs newest first, optionally of one status and one owner; (jobs, next cursor)."""
        where: list[str] = []
        args: list[str | int] = []
        if owner is not None:
            where.append("owner = ?")
            args.append(owner)
        if cursor is not None:
            where.append("rowid < ?")
            args.append(cursor)
        if status is not None:
            where.append("status = ?")
            args.append(status)
        sql = f"SELECT rowid AS seq, {self._JOB_COLUMNS} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        rows = self._conn().execute(sql + " ORDER BY rowid DESC LIMIT ?", (*args, limit + 1)).fetchall()
        nxt = rows[limit - 1]["seq"] if len(rows) > limit else None
        return [self._job(r) for r in rows[:limit]], nxt

    def set_job_status(self, job_id: str, status: str) -> None:
        """queued/running -> ``status``; entering ``running`` starts the clock of its ETA."""
        conn = self._conn()
        with conn:
            if status == "running":
                conn.execute(
                    "UPDATE jobs SET status = 'running', updated_at = ?, run_started_at = ?,"
                    " run_start_pairs = done_pairs WHERE id = ? AND status IN ('queued', 'running')",
                    (_now(), time.time(), job_id),
                )
            else:
                conn.execute(
                    "UPDATE jobs SET status = ?, updated_at = ? WHERE id = ? AND status IN ('queued', 'running')",
                    (status, _now(), job_id),
                )

    def requeue_job(self, job_id: str) -> bool:
        """failed/cancelled -> queued (its tiles are kept); False otherwise."""
        conn = self._conn()
        with conn:
            cur = conn.execute(
                "UPDATE jobs SET status = 'queued', error = NULL, updated_at = ? WHERE id = ?"
                " AND status IN ('failed', 'cancelled')",
                (_now(), job_id),
            )
        return cur.rowcount > 0

    def delete_job(self, job_id: str) -> bool:
        """Remove an ended job with its tiles and result (False: unknown, or still queued
        or running); works on a full disk too."""

        def delete() -> bool:
            conn = self._conn()
            with conn:
                cur = conn.execute("DELETE FROM jobs WHERE id = ? AND status NOT IN ('queued', 'running')", (job_id,))
            return cur.rowcount > 0

        return self._freeing(delete)

    def cancel_job(self, job_id: str) -> bool:
        """queued/running -> cancelled; False when the job had already ended."""
        conn = self._conn()
        with conn:
            cur = conn.execute(
                "UPDATE jobs SET status = 'cancelled', updated_at = ? WHERE id = ? AND status IN ('queued', 'running')",
                (_now(), job_id),
            )
        return cur.rowcount > 0

    def finish_job(self, job_id: str, status: str, error: str | None = None) -> None:
        conn = self._conn()
        with conn:
            conn.execute(
                "UPDATE jobs SET status = ?, error = ?, updated_at = ? WHERE id = ?"
                " AND status IN ('queued', 'running')",
                (status, error, _now(), job_id),
            )

    def set_job_progress(self, job_id: str, done: int, progress: dict, checkpoint: dict | None = None) -> None:
        """A running job's steps done (a registration's iterations) and its latest figures,
        with (when given) where it stands, to resume from: in one transaction."""
        conn = self._conn()
        with conn:
            conn.execute(
                "UPDATE jobs SET done_pairs = ?, progress = ?, checkpoint = COALESCE(?, checkpoint), updated_at = ?"
                " WHERE id = ? AND status = 'running'",
                (done, json.dumps(progress), None if checkpoint is None else json.dumps(checkpoint), _now(), job_id),
            )

    def job_checkpoint(self, job_id: str) -> dict | None:
        """Where a registration stood at its latest checkpoint (None: none kept)."""
        row = self._conn().execute("SELECT checkpoint FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None or row["checkpoint"] is None else json.loads(row["checkpoint"])

    def put_tile(self, job_id: str, tile: int, cross_terms: np.ndarray, n_pairs: int) -> None:
        """Keep a finished tile and count its pairs done, in one transaction."""
        conn = self._conn()
        with conn:
            cur = conn.execute(
                "INSERT OR IGNORE INTO tiles (job_id, tile, cross_terms) VALUES (?, ?, ?)",
                (job_id, tile, _blob(cross_terms)),
            )
            if cur.rowcount:
                conn.execute(
                    "UPDATE jobs SET done_pairs = done_pairs + ?, updated_at = ? WHERE id = ?",
                    (n_pairs, _now(), job_id),
                )

    def job_tiles(self, job_id: str) -> dict[int, np.ndarray]:
        """Finished tiles: (2, k) cross terms and their bounds (tiles an earlier version
        stored without bounds are left out: they are computed again)."""
        rows = self._conn().execute("SELECT tile, cross_terms FROM tiles WHERE job_id = ?", (job_id,))
        tiles = {r["tile"]: _array(r["cross_terms"]) for r in rows}
        return {t: a for t, a in tiles.items() if a.ndim == 2}

    def put_result(
        self, job_id: str, squared_distances: np.ndarray, bounds: np.ndarray, estimates: np.ndarray | None = None
    ) -> None:
        """Keep the matrix and its bounds (and a spectral matrix's error estimates), mark the
        job succeeded and drop its tiles, in one transaction."""
        layers = [squared_distances, bounds] + ([] if estimates is None else [estimates])
        conn = self._conn()
        with conn:
            cur = conn.execute(
                "UPDATE jobs SET result = ?, status = 'succeeded', updated_at = ?, done_pairs = total_pairs"
                " WHERE id = ? AND status IN ('queued', 'running')",
                (_blob(np.stack(layers)), _now(), job_id),
            )
            if cur.rowcount:
                conn.execute("DELETE FROM tiles WHERE job_id = ?", (job_id,))

    def job_result(self, job_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """(squared distances, their bounds, the error estimates of a spectral matrix or
        None for an exact one); the bounds are NaN for a result an earlier version stored
        without them."""
        row = self._conn().execute("SELECT result FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None or row["result"] is None:
            return None
        a = _array(row["result"])
        if a.ndim != 3:
            return a, np.full_like(a, np.nan), None
        return a[0], a[1], (a[2] if len(a) > 2 else None)

    def count_active_jobs(self, owner: str) -> int:
        """``owner``'s queued and running jobs."""
        q = "SELECT COUNT(*) FROM jobs WHERE owner = ? AND status IN ('queued', 'running')"
        return self._conn().execute(q, (owner,)).fetchone()[0]

    def unfinished_jobs(self) -> list[str]:
        rows = (
            self._conn()
            .execute("SELECT id FROM jobs WHERE status IN ('queued', 'running') ORDER BY created_at")
            .fetchall()
        )
        return [r["id"] for r in rows]
