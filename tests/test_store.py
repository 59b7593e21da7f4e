"""Tests of the result store: lossless payloads, replace/ordering semantics, crash safety under SIGKILL,
a reader process running against a writer process, and refusal of paths that are not stores, and check/repair/export of damaged stores.

The payload oracle compares arrays bit for bit (dtype, shape, ``tobytes()``) and scalars by exact type
and value, so a silent conversion (float32 → float64, bool → int, NaN → None) fails the test.
"""

from __future__ import annotations

import logging
import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import platformdirs
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cop_app.io.store import (
    SCHEMA_VERSION,
    STORE_ENV_VAR,
    ResultStore,
    StoreError,
    check_store,
    decode_payload,
    default_store_path,
    encode_payload,
    export_store,
    repair_store,
)

KEY = "0123456789abcdef"


def assert_same(a: Any, b: Any, where: str = "payload") -> None:
    """``b`` is an exact copy of ``a``: same types, same array bytes, NaN where NaN was."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} came back as {type(b).__name__}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype, f"{where}: dtype {a.dtype} came back as {b.dtype}"
        assert a.shape == b.shape, f"{where}: shape {a.shape} came back as {b.shape}"
        assert a.tobytes() == b.tobytes(), f"{where}: values differ"
    elif isinstance(a, float):
        if math.isnan(a):
            assert math.isnan(b), f"{where}: NaN came back as {b!r}"
        else:
            assert a == b and math.copysign(1.0, a) == math.copysign(1.0, b), f"{where}: {a!r} came back as {b!r}"
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} came back as {list(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, list):
        assert len(a) == len(b), f"{where}: length {len(a)} came back as {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} came back as {b!r}"


def rich_payload() -> dict[str, Any]:
    rng = np.random.default_rng(7)
    return {
        "status": "converged",
        "iterations": 412,
        "big_int": 2**70,
        "converged": True,
        "flag_is_not_int": False,
        "cost": float("nan"),
        "bounds": [float("-inf"), -0.0, float("inf"), 1e-310],
        "message": None,
        "unicode": "Böhm — ω_body ✓",
        "trajectory": {
            "t_s": np.linspace(0.0, 2.0, 11),
            "pos_m": rng.standard_normal((11, 3)),
            "quat_wxyz_f32": rng.standard_normal((11, 4)).astype(np.float32),
            "fortran": np.asfortranarray(rng.standard_normal((3, 5))),
            "segments_i8": np.array([-128, 0, 127], dtype=np.int8),
            "huge_u64": np.array([0, 2**64 - 1], dtype=np.uint64),
            "mask": np.array([[True, False], [False, True]]),
            "complex": np.array([1 + 2j, np.nan + 0j], dtype=np.complex128),
            "with_nan": np.array([np.nan, np.inf, -np.inf, -0.0]),
            "scalar0d": np.array(3.5, dtype=np.float16),
            "empty": np.zeros((0, 3), dtype=np.int32),
            "names": np.array(["sis", "cop"]),
            "raw": np.array([b"\x00\xff", b"ab"]),
            "when": np.array(["2022-05-23", "NaT"], dtype="datetime64[D]"),
            "big_endian": np.arange(4, dtype=">i4"),
            "structured": np.array([(1, 2.5)], dtype=[("k", "<i2"), ("v", "<f8")]),
        },
        "history": [{"iter": i, "J": float(i) / 3, "grad": np.full(2, i, dtype=np.int64)} for i in range(3)],
        "nested": [[[]], {}, [None, [np.eye(2)]]],
        "__ndarray__": "a user key that looks like the array marker",
        "lookalike": {"__ndarray__": 0},
        "lookalike2": {"__dict__": {"__ndarray__": 1}},
    }


@pytest.fixture
def store(tmp_path: Path):
    with ResultStore(tmp_path / "results.sqlite") as s:
        yield s


# ---- payload encoding ----------------------------------------------------------------------------


def test_round_trip_through_the_database_is_exact(tmp_path: Path):
    payload = rich_payload()
    path = tmp_path / "deep" / "er" / "results.sqlite"
    with ResultStore(path) as s:
        s.put_stage(KEY, "cop", payload)
        s.put_blob(KEY, "cop/trajectory", payload)
        point_id = s.add_point(KEY, payload)
    with ResultStore(path) as s:  # a fresh connection: nothing is served from memory
        assert_same(payload, s.get_stage(KEY, "cop"))
        assert_same(payload, s.get_blob(KEY, "cop/trajectory"))
        got = s.get_point(point_id)
        assert got is not None and got.pop("id") == point_id
        assert_same(payload, got)


def test_documented_conversions_tuples_and_numpy_scalars():
    doc, arrays = encode_payload({"t": (1, 2.0), "f": np.float32(1.5), "i": np.int64(-3), "b": np.bool_(True)})
    assert arrays is None
    got = decode_payload(doc, arrays)
    assert_same({"t": [1, 2.0], "f": 1.5, "i": -3, "b": True}, got)


@pytest.mark.parametrize(
    ("payload", "where"),
    [
        ({"a": [1, np.array([object()], dtype=object)]}, "payload['a'][1]"),
        ({"a": {3: "int key"}}, "payload['a']"),
        ({"a": {1, 2}}, "payload['a']"),
        ({"a": np.ma.masked_array([1.0, 2.0], mask=[True, False])}, "payload['a']"),
    ],
)
def test_unsupported_values_are_refused_with_their_place(store: ResultStore, payload: dict, where: str):
    with pytest.raises(StoreError, match=f"'cop'.*{KEY}.*{re.escape(where)}"):
        store.put_stage(KEY, "cop", payload)
    assert store.get_stage(KEY, "cop") is None


scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
)
arrays = hnp.arrays(
    dtype=st.one_of(hnp.scalar_dtypes(), hnp.unicode_string_dtypes(max_len=3), hnp.byte_string_dtypes(max_len=3)),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
)
keys = st.one_of(st.text(max_size=5), st.sampled_from(["__ndarray__", "__dict__"]))
trees = st.recursive(
    st.one_of(scalars, arrays),
    lambda children: st.one_of(st.lists(children, max_size=3), st.dictionaries(keys, children, max_size=3)),
    max_leaves=8,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(keys, trees, max_size=4))
def test_any_payload_round_trips_bit_for_bit(payload: dict):
    assert_same(payload, decode_payload(*encode_payload(payload)))


# ---- semantics -----------------------------------------------------------------------------------


def test_problems_are_idempotent_and_listed(store: ResultStore):
    store.put_problem(KEY, {"name": "hover", "vehicle": {"mass_kg": 1.2}})
    store.put_problem(KEY, {"name": "hover", "vehicle": {"mass_kg": 1.2}})
    store.put_problem(KEY, {"name": "renamed copy", "vehicle": {"mass_kg": 1.2}})
    store.put_problem("other", {"name": "figure8"})
    assert store.get_problem(KEY) == {"name": "hover", "vehicle": {"mass_kg": 1.2}}
    assert store.get_problem("missing") is None
    listed = store.list_problems()
    assert [(p["key"], p["name"]) for p in listed] == [(KEY, "hover"), ("other", "figure8")]
    assert all(isinstance(p["created"], float) and abs(p["created"] - time.time()) < 60 for p in listed)


def test_put_stage_replaces(store: ResultStore):
    store.put_stage(KEY, "sis", {"x": np.arange(5), "old_only": 1})
    store.put_stage(KEY, "cop", {"J": 1.0})
    store.put_stage("other", "sis", {"untouched": True})
    store.put_stage(KEY, "sis", {"J": 2.0})  # no arrays this time: none may linger
    assert_same({"J": 2.0}, store.get_stage(KEY, "sis"))
    assert store.list_stages(KEY) == ["cop", "sis"]
    assert store.get_stage("other", "sis") == {"untouched": True}
    assert store.get_stage(KEY, "preconditioning") is None
    with sqlite3.connect(store.path) as raw:
        assert raw.execute(
            "SELECT COUNT(*), MAX(arrays IS NULL) FROM stages WHERE stage = 'sis' AND key = ?", (KEY,)
        ).fetchone() == (1, 1)


def test_points_have_increasing_ids_in_order_and_ids_are_not_reused(store: ResultStore):
    ids_a = []
    for i in range(4):
        ids_a.append(store.add_point(KEY, {"w": [i, 1.0 - i]}))
        store.add_point("other", {"w": [-1, -1]})
    assert ids_a == sorted(ids_a) and len(set(ids_a)) == 4
    listed = store.list_points(KEY)
    assert [p["id"] for p in listed] == ids_a
    assert [p["w"] for p in listed] == [[i, 1.0 - i] for i in range(4)]
    assert store.get_point(ids_a[1]) == {"w": [1, 0.0], "id": ids_a[1]}

    assert store.delete_point(ids_a[1]) is True
    assert store.delete_point(ids_a[1]) is False
    assert store.get_point(ids_a[1]) is None
    assert [p["id"] for p in store.list_points(KEY)] == [ids_a[0], ids_a[2], ids_a[3]]
    last = max(p["id"] for p in store.list_points("other"))
    store.delete_point(last)
    assert store.add_point(KEY, {"w": [9, 9]}) > last  # AUTOINCREMENT: a deleted id never comes back


def test_blobs_and_listing_by_prefix(store: ResultStore):
    store.put_blob(KEY, "eval/monte_carlo", {"rmse_m": np.array([0.1, 0.2])})
    store.put_blob(KEY, "eval/nominal", {"rmse_m": 0.05})
    store.put_blob(KEY, "campaign/3", {"seed": 3})
    store.put_blob(KEY, "eval/nominal", {"rmse_m": 0.04})
    assert store.list_blobs(KEY) == ["campaign/3", "eval/monte_carlo", "eval/nominal"]
    assert store.list_blobs(KEY, prefix="eval/") == ["eval/monte_carlo", "eval/nominal"]
    assert store.get_blob(KEY, "eval/nominal") == {"rmse_m": 0.04}
    assert store.get_blob(KEY, "nope") is None


def test_transaction_is_all_or_nothing_and_nests(store: ResultStore):
    store.put_stage(KEY, "sis", {"v": 1})
    with pytest.raises(KeyError):
        with store.transaction():
            store.put_stage(KEY, "sis", {"v": 2})
            store.put_stage(KEY, "cop", {"v": 2})
            raise KeyError("boom")
    assert store.get_stage(KEY, "sis") == {"v": 1} and store.get_stage(KEY, "cop") is None

    with store.transaction():
        store.put_stage(KEY, "cop", {"v": 3})
        with pytest.raises(ValueError):
            with store.transaction():
                store.put_blob(KEY, "inner", {"v": 3})
                raise ValueError
        store.put_blob(KEY, "after", {"v": 3})
    assert store.get_stage(KEY, "cop") == {"v": 3}
    assert store.list_blobs(KEY) == ["after"]


def test_threads_share_one_store(store: ResultStore):
    def work(t: int) -> None:
        for i in range(40):
            store.add_point(KEY, {"t": t, "i": i})
            if i % 10 == 0:
                store.list_points(KEY)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    points = store.list_points(KEY)
    assert len(points) == 160 and len({p["id"] for p in points}) == 160
    for t in range(4):
        assert [p["i"] for p in points if p["t"] == t] == list(range(40))


def test_closed_store_refuses_use(tmp_path: Path):
    s = ResultStore(tmp_path / "r.sqlite")
    s.close()
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.get_stage(KEY, "cop")


def test_wal_mode_and_busy_timeout(store: ResultStore):
    assert store._query("PRAGMA journal_mode")[0][0] == "wal"
    assert store._query("PRAGMA busy_timeout")[0][0] == 10_000
    assert store._query("PRAGMA synchronous")[0][0] == 1  # NORMAL


# ---- other processes -----------------------------------------------------------------------------

KILLED_WRITER = textwrap.dedent(
    """
    import sys, time, pathlib
    import numpy as np
    from cop_app.io.store import ResultStore

    store = ResultStore(sys.argv[1])
    for i in range(5):
        store.put_stage("K", f"stage{i}", {"i": i, "x": np.full(100, i, dtype=np.int16)})
    with store.transaction():
        rng = np.random.default_rng(0)
        for i in range(400):  # ~6.4 MB, more than SQLite's page cache: pages spill into the WAL
            store.put_blob("K", f"uncommitted{i}", {"x": rng.random(2000)})
        store.put_stage("K", "stage0", {"overwritten": True})
        store.add_point("K", {"uncommitted": True})
        pathlib.Path(sys.argv[2]).touch()
        time.sleep(60)
    """
)


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"child exited early ({proc.returncode}): {proc.stderr.read().decode()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("child did not reach the marker in time")
        time.sleep(0.02)


def test_writer_killed_mid_transaction_loses_only_that_transaction(tmp_path: Path):
    path, marker = tmp_path / "results.sqlite", tmp_path / "inside-transaction"
    with ResultStore(path) as s:
        s.put_problem("K", {"name": "hover"})
        first = s.add_point("K", {"committed": True})
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path), str(marker)], stderr=subprocess.PIPE)
    try:
        _wait_for(marker, proc)
        wal_bytes = Path(f"{path}-wal").stat().st_size
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert wal_bytes > 4_000_000, "the uncommitted transaction should have spilled into the WAL"

    with ResultStore(path) as s:
        assert s.recovered_from is None
        assert s.get_problem("K") == {"name": "hover"}
        assert s.list_stages("K") == [f"stage{i}" for i in range(5)]
        for i in range(5):
            assert_same({"i": i, "x": np.full(100, i, dtype=np.int16)}, s.get_stage("K", f"stage{i}"))
        assert s.list_blobs("K") == []
        assert s.list_points("K") == [{"committed": True, "id": first}]
        s.put_stage("K", "after", {"ok": True})  # and it is writable again
        assert s.get_stage("K", "after") == {"ok": True}
    with sqlite3.connect(path) as raw:
        assert raw.execute("PRAGMA integrity_check").fetchone() == ("ok",)


REPEATED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from cop_app.io.store import ResultStore

    store = ResultStore(sys.argv[1])
    for i in range(int(sys.argv[2])):
        with store.transaction():
            store.put_stage("K", "cop", {"i": i, "x": np.full((50, 3), float(i)), "tag": f"v{i}"})
            time.sleep(0.003)  # widen the window in which a non-atomic writer would be caught
            store.add_point("K", {"i": i})
            store.put_blob("K", "eval", {"i": i})
        time.sleep(0.002)
    """
)


def test_reader_process_sees_consistent_snapshots_while_a_writer_process_writes(tmp_path: Path):
    path, n = tmp_path / "results.sqlite", 150
    reader = ResultStore(path)
    proc = subprocess.Popen([sys.executable, "-c", REPEATED_WRITER, str(path), str(n)], stderr=subprocess.PIPE)
    seen: set[int] = set()
    last_i, last_points, reads = -1, 0, 0
    deadline = time.monotonic() + 40
    try:
        while proc.poll() is None:
            assert time.monotonic() < deadline, "writer did not finish in time"
            stage = reader.get_stage("K", "cop")
            if stage is None:
                continue
            i = stage["i"]
            # one row is never torn: its array and its tag belong to the same write
            assert stage["x"].shape == (50, 3) and np.all(stage["x"] == float(i)) and stage["tag"] == f"v{i}"
            assert i >= last_i, "a committed result went backwards"
            # the point and blob of write i were committed together with the stage: a later read has them
            points = reader.list_points("K")
            assert [p["i"] for p in points] == list(range(len(points))), "points form a committed prefix"
            assert [p["id"] for p in points] == sorted(p["id"] for p in points)
            assert len(points) >= i + 1 and len(points) >= last_points
            assert reader.get_blob("K", "eval")["i"] >= i
            seen.add(i)
            last_i, last_points, reads = i, len(points), reads + 1
        stderr = proc.stderr.read().decode()
        assert proc.returncode == 0, stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert reads >= 5 and len(seen) >= 3, f"reader overlapped too little with the writer ({reads} reads, {seen})"
    assert reader.get_stage("K", "cop")["i"] == n - 1
    assert [p["i"] for p in reader.list_points("K")] == list(range(n))
    reader.close()


# ---- damaged files and rows ----------------------------------------------------------------------


def _snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every entry below ``folder``: file bytes, or None for a folder."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize(
    "kind", ["text file", "folder", "folder with files", "binary garbage with a -wal side file", "below a file"]
)
def test_a_path_that_is_not_a_store_is_refused_and_left_untouched(tmp_path: Path, kind: str):
    if kind == "text file":
        path = tmp_path / "notes.txt"
        path.write_text("my notes\n" * 100)
    elif kind == "folder":
        path = tmp_path / "results"
        path.mkdir()
    elif kind == "folder with files":
        path = tmp_path / "project"
        path.mkdir()
        (path / "a.py").write_text("print(1)\n")
    elif kind == "binary garbage with a -wal side file":
        path = tmp_path / "results.sqlite"
        path.write_bytes(b"this is not an SQLite database\x00\xff" * 200)
        Path(f"{path}-wal").write_bytes(b"stale side file")
    else:
        (tmp_path / "file").write_text("x")
        path = tmp_path / "file" / "results.sqlite"
    before = _snapshot(tmp_path)
    with pytest.raises(StoreError, match=re.escape(str(path))):
        ResultStore(path)
    assert _snapshot(tmp_path) == before, "refusing must not create, rename or change anything"


def test_a_damaged_sqlite_file_is_refused_untouched_and_repair_keeps_its_readable_rows(tmp_path: Path):
    path = tmp_path / "results.sqlite"
    damaged = b"SQLite format 3\x00" + b"\x07" * 5000
    path.write_bytes(damaged)
    with pytest.raises(StoreError, match="damaged.*store repair"):
        ResultStore(path)
    assert path.read_bytes() == damaged and sorted(os.listdir(tmp_path)) == ["results.sqlite"]
    with pytest.raises(StoreError, match="unreadable|not a COP Studio"):
        repair_store(path)  # nothing of it can be read: it stays where it is
    assert path.read_bytes() == damaged


def _store_with_rows(path: Path, n: int = 400) -> None:
    with ResultStore(path) as s:
        s.put_problem(KEY, {"name": "demo"})
        for i in range(n):
            s.put_stage(KEY, f"stage{i:04d}", {"i": i, "x": np.full(60, float(i))})
        s.add_point(KEY, {"weights": [0.2, 0.3, 0.5]})
    with sqlite3.connect(path) as raw:  # fold the WAL into the main file, as a closed store is
        raw.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    raw.close()


def test_damage_inside_pages_and_rows_is_found_by_check_and_repaired(tmp_path: Path):
    path = tmp_path / "results.sqlite"
    _store_with_rows(path)
    with sqlite3.connect(path) as raw:
        raw.execute("UPDATE stages SET doc = 'not json' WHERE stage = 'stage0007'")
        page_size = raw.execute("PRAGMA page_size").fetchone()[0]
        pages = raw.execute("PRAGMA page_count").fetchone()[0]
    raw.close()
    assert check_store(path)["ok"] is False
    # overwrite one page in the middle of the file (a leaf of the stages table) with garbage
    data = bytearray(path.read_bytes())
    victim = pages // 2
    data[victim * page_size : (victim + 1) * page_size] = b"\xa5" * page_size
    path.write_bytes(bytes(data))
    report = check_store(path)
    assert not report["ok"] and report["integrity"] != "ok"
    assert "stages" in report["damaged"]
    kept = report["rows"]["stages"]
    assert 300 < kept < 399, report  # most rows survive; the damaged page and row do not
    repaired = repair_store(path)
    aside = Path(repaired["moved_to"])
    assert aside.read_bytes() == bytes(data), "the damaged original is kept byte for byte"
    after = check_store(path)
    assert after["ok"] and after["integrity"] == "ok" and after["rows"]["stages"] == kept
    with ResultStore(path) as s:
        stages = s.list_stages(KEY)
        assert len(stages) == kept and "stage0007" not in stages
        for name in stages:
            i = int(name[5:])
            assert_same({"i": i, "x": np.full(60, float(i))}, s.get_stage(KEY, name))
        assert s.get_problem(KEY) == {"name": "demo"}


def test_export_writes_every_readable_row_as_json(tmp_path: Path):
    import json

    path = tmp_path / "results.sqlite"
    _store_with_rows(path, n=5)
    out = tmp_path / "dump.json"
    report = export_store(path, out)
    doc = json.loads(out.read_text())
    assert report["ok"] and [r["stage"] for r in doc["stages"]] == [f"stage{i:04d}" for i in range(5)]
    assert doc["stages"][3]["payload"]["x"] == {"dtype": "float64", "shape": [60], "data": [3.0] * 60}
    assert doc["points"][0]["payload"] == {"weights": [0.2, 0.3, 0.5]}


def test_each_stored_stage_is_checkpointed_into_the_main_file(tmp_path: Path):
    """A finished stage survives losing the -wal file (a crash plus a careless clean-up)."""
    path = tmp_path / "results.sqlite"
    s = ResultStore(path)
    for i in range(5):
        s.put_stage(KEY, f"s{i}", {"i": i})
    copy = tmp_path / "copy.sqlite"
    copy.write_bytes(path.read_bytes())  # the main file alone, without its -wal, while the store is open
    s.close()
    with ResultStore(copy) as c:
        assert c.list_stages(KEY) == [f"s{i}" for i in range(5)]


def test_newer_schema_version_is_refused_and_left_alone(tmp_path: Path):
    path = tmp_path / "results.sqlite"
    with ResultStore(path) as s:
        s.put_stage(KEY, "cop", {"v": 1})
    with sqlite3.connect(path) as raw:
        raw.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    raw.close()
    with pytest.raises(StoreError, match=rf"{path.name}.*version {SCHEMA_VERSION + 1}"):
        ResultStore(path)
    assert path.exists() and not list(tmp_path.glob("*.corrupt-*"))


def test_someone_elses_database_is_refused(tmp_path: Path):
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as raw:
        raw.execute("CREATE TABLE customers (id INTEGER)")
    raw.close()
    with pytest.raises(StoreError, match="not a COP Studio result store.*customers"):
        ResultStore(path)


@pytest.mark.parametrize(
    ("column", "bad"),
    [("doc", b"\xff\xfe\x00 not json"), ("doc", '{"x": {"__ndarray__": 7}}'), ("arrays", b"PK\x03\x04 truncated zip")],
)
def test_corrupt_stage_row_raises_naming_the_stage(
    store: ResultStore, caplog: pytest.LogCaptureFixture, column: str, bad: bytes | str
):
    store.put_stage(KEY, "sis", {"x": np.arange(3)})
    store.put_stage(KEY, "cop", {"x": np.arange(4)})
    with sqlite3.connect(store.path) as raw:
        raw.execute(f"UPDATE stages SET {column} = ? WHERE stage = 'sis'", (bad,))
    raw.close()
    with caplog.at_level(logging.ERROR, logger="cop_app.io.store"), pytest.raises(StoreError, match=f"'sis'.*{KEY}"):
        store.get_stage(KEY, "sis")
    assert any("'sis'" in r.getMessage() for r in caplog.records)
    assert store.list_stages(KEY) == ["cop", "sis"]  # still listed, still in the file
    assert_same({"x": np.arange(4)}, store.get_stage(KEY, "cop"))


def test_corrupt_point_is_skipped_by_list_points(store: ResultStore, caplog: pytest.LogCaptureFixture):
    ids = [store.add_point(KEY, {"i": i, "x": np.full(2, i)}) for i in range(3)]
    with sqlite3.connect(store.path) as raw:
        raw.execute("UPDATE points SET doc = ? WHERE id = ?", (b"\x00garbage", ids[1]))
    raw.close()
    with caplog.at_level(logging.WARNING, logger="cop_app.io.store"):
        listed = store.list_points(KEY)
    assert [p["id"] for p in listed] == [ids[0], ids[2]]
    assert any(r.levelno == logging.WARNING and f"point {ids[1]}" in r.getMessage() for r in caplog.records)
    with pytest.raises(StoreError, match=f"point {ids[1]}"):
        store.get_point(ids[1])


# ---- location ------------------------------------------------------------------------------------


def test_env_var_chooses_the_store_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    target = tmp_path / "made" / "by" / "env.sqlite"
    monkeypatch.setenv(STORE_ENV_VAR, str(target))
    assert default_store_path() == target
    with ResultStore() as s:
        assert s.path == target
        s.put_stage(KEY, "cop", {"v": 1})
    assert target.is_file()
    monkeypatch.delenv(STORE_ENV_VAR)
    assert default_store_path() == platformdirs.user_data_path("cop-studio") / "results.sqlite"
