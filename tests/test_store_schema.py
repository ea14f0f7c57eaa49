"""The store's schema: written whole in one place, and older stores brought up to it."""

from helpers import downgrade_store


def test_a_new_store_has_the_whole_schema_and_an_old_one_is_brought_up_to_it(tmp_path):
    """SCHEMA alone makes every column; a jobs table of the first layout gains them."""
    import sqlite3

    from service.store.database import Store
    from service.store.schema import SCHEMA

    fresh = sqlite3.connect(":memory:")
    fresh.executescript(SCHEMA)
    want = {r[1] for r in fresh.execute("PRAGMA table_info(jobs)")}
    Store(tmp_path / "new").close()
    old = tmp_path / "old"
    old.mkdir()
    conn = sqlite3.connect(old / "currents.sqlite3")
    conn.executescript(SCHEMA.split("CREATE TABLE IF NOT EXISTS jobs")[0])
    conn.execute(
        "CREATE TABLE jobs (id TEXT PRIMARY KEY, status TEXT NOT NULL, metric_key TEXT NOT NULL, rows TEXT NOT "
        "NULL, columns TEXT, total_pairs INTEGER NOT NULL, done_pairs INTEGER NOT NULL DEFAULT 0, "
        "tile_evaluations INTEGER NOT NULL, error TEXT, created_at TEXT NOT NULL, updated_at TEXT NOT NULL, "
        "result BLOB)"
    )
    conn.commit()
    conn.close()
    Store(old).close()
    for folder in ("new", "old"):
        got = sqlite3.connect(tmp_path / folder / "currents.sqlite3")
        assert {r[1] for r in got.execute("PRAGMA table_info(jobs)")} == want, folder


def test_a_store_is_stamped_with_its_version_and_a_newer_one_is_refused(tmp_path):
    """Migrations run from the stamped version; a store from a later version is not opened
    (its tables may mean something this version cannot read)."""
    import sqlite3

    import pytest

    from service.store.database import Store
    from service.store.directory import DirectoryUnusable
    from service.store.schema import MIGRATIONS, VERSION

    Store(tmp_path).close()
    conn = sqlite3.connect(tmp_path / "currents.sqlite3")
    assert conn.execute("PRAGMA user_version").fetchone()[0] == VERSION == len(MIGRATIONS)
    conn.execute(f"PRAGMA user_version = {VERSION + 1}")
    conn.commit()
    conn.close()
    with pytest.raises(DirectoryUnusable, match=f"version {VERSION + 1}, newer"):
        Store(tmp_path)


def test_jobs_of_an_earlier_version_gain_their_metrics_binding(tmp_path):
    """Version 1 -> 2: a job kept before jobs carried their binding gets the kind of its
    shapes and the largest of their dimensions; one whose shapes are gone reads as gone."""
    import json
    import sqlite3

    import numpy as np
    import pytest

    from service.domain import geometry
    from service.domain.errors import ShapeGone
    from service.domain.shapes import from_arrays
    from service.jobs.kinds import MatrixJob, job_of
    from service.store.database import Store

    store = Store(tmp_path)
    t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    flat = from_arrays(
        np.stack([np.cos(t), np.sin(t)], 1), edges=np.stack([np.arange(12), (np.arange(12) + 1) % 12], 1)
    )
    raised = from_arrays(np.stack([np.cos(t), np.sin(t), 0.1 * t], 1), edges=np.asarray(flat.elements))
    a = store.add_shape(flat, geometry.all_representations(flat))[0]["id"]
    b = store.add_shape(raised, geometry.all_representations(raised))[0]["id"]
    key = '{"kernel":"gaussian","lengthscale":0.5,"metric":"currents","precision":"auto"}'
    store.create_job("old", key, [a, b], None, 3, 1000)
    store.create_job("gone", key, [a, "0" * 32], None, 3, 1000)
    store.close()
    conn = sqlite3.connect(tmp_path / "currents.sqlite3")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    store = Store(tmp_path)
    row = store.get_job("old")
    assert row["params"]["bound"] == {"kind": "curve", "dim": 3}
    job = job_of(row)
    assert isinstance(job, MatrixJob) and (job.metric.kind, job.metric.dim) == ("curve", 3)
    assert json.loads(key) == job.metric.spec.to_dict()
    with pytest.raises(ShapeGone):
        job_of(store.get_job("gone"))


def test_shapes_of_an_earlier_version_gain_their_diameters(tmp_path):
    """Version 3 -> 4: a store's shapes state their bounding box's diagonal, read from the
    stored vertices (the column dropped here, as a version-3 store lacks it)."""

    import numpy as np

    from service.domain import geometry
    from service.domain.shapes import from_arrays
    from service.store.database import Store

    store = Store(tmp_path)
    x = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 12.0]])
    tetra = from_arrays(x, faces=np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]))
    sid = store.add_shape(tetra, geometry.all_representations(tetra))[0]["id"]
    store.close()
    downgrade_store(tmp_path, "ALTER TABLE shapes DROP COLUMN diameter", 3)
    store = Store(tmp_path)
    assert store.get_record(sid)["diameter"] == 13.0


def test_shapes_of_an_earlier_version_gain_their_boxes(tmp_path):
    """Version 5 -> 6: a store's shapes keep their box, read from the stored vertices (the
    table dropped here, as a version-5 store lacks it), which the spectral path's outlines
    read instead of the geometry."""

    import numpy as np

    from service.domain import geometry
    from service.domain.shapes import from_arrays
    from service.store.database import Store

    store = Store(tmp_path)
    x = np.array([[0.0, -1.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 12.0]])
    tetra = from_arrays(x, faces=np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]))
    sid = store.add_shape(tetra, geometry.all_representations(tetra))[0]["id"]
    assert np.array_equal(store.outlines([sid], store.load_shape)[sid].box, [[0, -1, 0], [3, 4, 12]])
    store.close()
    downgrade_store(tmp_path, "DROP TABLE shape_boxes", 5)
    store = Store(tmp_path)
    outline = store.outlines([sid, "0" * 32], store.load_shape)
    assert list(outline) == [sid] and np.array_equal(outline[sid].box, [[0, -1, 0], [3, 4, 12]])
    assert (outline[sid].kind, outline[sid].dim, outline[sid].n_elements) == ("surface", 3, 4)
    assert outline[sid].load().content_hash()[:32] == sid
    store.close()
