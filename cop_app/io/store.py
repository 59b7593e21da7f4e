"""The result store: planning results on disk, shared between processes (SQLite, WAL mode).

Every result of the planning pipeline is filed under a *problem key*, the content hash returned by
:meth:`cop_app.config.Preset.problem_key`:

=========  ==========================================================================================
table      contents
=========  ==========================================================================================
problems   one row per key: the preset as a dict, its name and the creation time
stages     one row per ``(key, stage)``: preconditioning, the three single-objective optimisations,
           SIS, COP; writing a stage again replaces it
points     user Pareto points, each with its own integer id (ids are never reused)
blobs      generic named results per key: trajectories, cost histories, evaluations, campaign entries
=========  ==========================================================================================

**Payloads** are nested dicts (string keys) and lists of ``str``, ``int``, ``float`` (NaN and
infinities included), ``bool``, ``None`` and NumPy arrays of any non-object dtype and any shape.
They are stored losslessly as two columns: a JSON document for the structure, in which every array
is replaced by a reference ``{"__ndarray__": i}``, and an ``np.savez`` archive holding the arrays
(loaded with ``allow_pickle=False``). Reading a payload back gives arrays with identical dtype,
shape and values, and Python scalars. Three conversions are made on the way in, all documented:
tuples become lists, NumPy scalars (``np.float64(1.0)``) become the equal Python scalar, and ndarray
subclasses come back as plain ``ndarray``. A dict whose only key is one of the two reserved marker
keys (``__ndarray__``, ``__dict__``) is escaped, so any string key round-trips.

**Durability.** Each write is one transaction (``BEGIN IMMEDIATE`` … ``COMMIT``), so a process
killed at any point leaves the file readable with every earlier committed result intact; the
half-written transaction is discarded by SQLite on the next open. Several writes can be grouped
into one transaction with :meth:`ResultStore.transaction`. The store runs in WAL mode, where
readers never block the writer and the writer never blocks readers, and with
``synchronous=NORMAL``: in WAL mode this is safe against corruption and against an application
crash (a committed transaction is in the WAL file, in the OS page cache); only an OS crash or power
loss may roll back the last few commits. These are recomputable planning results, so the fsync on
every commit that ``FULL`` costs is not worth it. Concurrent writers wait for each other up to the
busy timeout of 10 s.

**Corruption handling** loses nothing and never touches what is not a store. A row whose payload
cannot be decoded raises :class:`StoreError` naming the key and stage (or point id, or blob name)
and is logged; :meth:`ResultStore.list_points` skips such rows with a warning. Opening refuses,
with a :class:`StoreError` and without creating, renaming or writing anything, a path that is a
folder or not a regular file, a non-empty file that is not an SQLite database, an SQLite database
of another application, and a damaged SQLite file. :func:`check_store` reports what is readable,
:func:`repair_store` copies every readable row into a fresh store, moving the damaged file aside
to ``<name>.corrupt-<timestamp>`` (with its ``-wal``/``-shm`` side files), and
:func:`export_store` writes every readable row to a JSON file (``cop-app store check|repair|export``).

**Checkpoints.** Every stage and point write is followed by a passive WAL checkpoint, so finished
stages are in the main file (not only in the ``-wal`` side file) as soon as they are stored.

One :class:`ResultStore` may be shared by the threads of one process (one connection, guarded by a
lock); each process opens its own (do not carry an open store across ``fork``).
"""

from __future__ import annotations

import io
import json
import logging
import os
import sqlite3
import stat
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import platformdirs

__all__ = [
    "SCHEMA_VERSION",
    "STORE_ENV_VAR",
    "ResultStore",
    "StoreError",
    "check_store",
    "check_store_path",
    "decode_payload",
    "default_store_path",
    "encode_payload",
    "export_store",
    "repair_store",
]

logger = logging.getLogger(__name__)

#: Version of the table layout below; a store written by a newer version is refused.
SCHEMA_VERSION = 1
#: Environment variable that overrides :func:`default_store_path`.
STORE_ENV_VAR = "COP_STUDIO_STORE"
#: How long a write waits for another process's write transaction before failing, in seconds.
BUSY_TIMEOUT_S = 10.0

_ARRAY_MARK = "__ndarray__"
_ESCAPE_MARK = "__dict__"
_SQLITE_HEADER = b"SQLite format 3\x00"
_SIDE_FILES = ("-wal", "-shm", "-journal")

_TABLES = (
    """CREATE TABLE IF NOT EXISTS problems (
        key TEXT PRIMARY KEY, name TEXT NOT NULL, created REAL NOT NULL, doc TEXT NOT NULL, arrays BLOB)""",
    """CREATE TABLE IF NOT EXISTS stages (
        key TEXT NOT NULL, stage TEXT NOT NULL, updated REAL NOT NULL, doc TEXT NOT NULL, arrays BLOB,
        PRIMARY KEY (key, stage))""",
    """CREATE TABLE IF NOT EXISTS points (
        id INTEGER PRIMARY KEY AUTOINCREMENT, key TEXT NOT NULL, created REAL NOT NULL, doc TEXT NOT NULL,
        arrays BLOB)""",
    "CREATE INDEX IF NOT EXISTS points_by_key ON points (key, id)",
    """CREATE TABLE IF NOT EXISTS blobs (
        key TEXT NOT NULL, name TEXT NOT NULL, updated REAL NOT NULL, doc TEXT NOT NULL, arrays BLOB,
        PRIMARY KEY (key, name))""",
)


class StoreError(RuntimeError):
    """The result store cannot do what was asked; the message names the file and what is wrong."""


def default_store_path() -> Path:
    """Where the store lives unless told otherwise.

    Returns:
        ``$COP_STUDIO_STORE`` if that environment variable is set and not empty, else
        ``platformdirs.user_data_path("cop-studio") / "results.sqlite"``.
    """
    override = os.environ.get(STORE_ENV_VAR)
    if override:
        return Path(override).expanduser()
    return platformdirs.user_data_path("cop-studio") / "results.sqlite"


# --------------------------------------------------------------------------------------------------
# payload encoding


def encode_payload(payload: Mapping[str, Any]) -> tuple[str, bytes | None]:
    """Encode a payload as a JSON document plus an ``np.savez`` archive of its arrays.

    Args:
        payload: nested dicts (string keys) and lists/tuples of str, int, float, bool, None,
            NumPy scalars and NumPy arrays (any non-object dtype, any shape).

    Returns:
        ``(doc, arrays)``: the JSON text, and the archive bytes or ``None`` if there are no arrays.

    Raises:
        ValueError: a value of an unsupported type, a non-string dict key, or an object array;
            the message gives its place in the payload, e.g. ``payload['x'][2]``.
    """
    if not isinstance(payload, Mapping):
        raise ValueError(f"payload must be a dict, got {type(payload).__name__}")
    arrays: list[np.ndarray] = []
    tree = _encode_node(payload, arrays, "payload")
    doc = json.dumps(tree, allow_nan=True, separators=(",", ":"))
    if not arrays:
        return doc, None
    buffer = io.BytesIO()
    np.savez(buffer, **{f"a{i}": a for i, a in enumerate(arrays)})
    return doc, buffer.getvalue()


def _encode_node(x: Any, arrays: list[np.ndarray], where: str) -> Any:
    """One node of the payload tree in its JSON form; arrays are appended to ``arrays``."""
    if x is None or type(x) in (bool, int, float, str):
        return x
    if isinstance(x, np.ndarray):
        if isinstance(x, np.ma.MaskedArray):
            raise ValueError(f"{where}: masked arrays are not supported (the mask would be lost)")
        if x.dtype.hasobject:
            raise ValueError(f"{where}: arrays of dtype {x.dtype} hold Python objects and cannot be stored")
        arrays.append(np.asarray(x))
        return {_ARRAY_MARK: len(arrays) - 1}
    if isinstance(x, np.generic):
        item = x.item()
        if type(item) not in (bool, int, float, str):
            raise ValueError(f"{where}: NumPy scalar of dtype {x.dtype} has no lossless Python equivalent")
        return item
    if isinstance(x, bool):
        return bool(x)
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return float(x)
    if isinstance(x, str):
        return str(x)
    if isinstance(x, Mapping):
        out: dict[str, Any] = {}
        for k, v in x.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: dict keys must be str, got {type(k).__name__} {k!r}")
            out[k] = _encode_node(v, arrays, f"{where}[{k!r}]")
        if len(out) == 1 and next(iter(out)) in (_ARRAY_MARK, _ESCAPE_MARK):
            return {_ESCAPE_MARK: out}
        return out
    if isinstance(x, list | tuple):
        return [_encode_node(v, arrays, f"{where}[{i}]") for i, v in enumerate(x)]
    raise ValueError(f"{where}: unsupported type {type(x).__name__}")


def decode_payload(doc: str | bytes, arrays: bytes | None) -> dict[str, Any]:
    """Inverse of :func:`encode_payload`.

    Raises:
        ValueError: (or another exception from ``json``/``numpy``) if the document or the archive is
            damaged, or the document refers to an array that is not in the archive.
    """
    tree = json.loads(doc)
    loaded: dict[str, np.ndarray] = {}
    if arrays is not None:
        with np.load(io.BytesIO(arrays), allow_pickle=False) as archive:
            loaded = {name: archive[name] for name in archive.files}
    payload = _decode_node(tree, loaded)
    if not isinstance(payload, dict):
        raise ValueError(f"payload is a {type(payload).__name__}, not a dict")
    return payload


def _decode_node(x: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(x, list):
        return [_decode_node(v, arrays) for v in x]
    if not isinstance(x, dict):
        return x
    if len(x) == 1:
        ((mark, value),) = x.items()
        if mark == _ARRAY_MARK:
            name = f"a{value}"
            if type(value) is not int or name not in arrays:
                raise ValueError(f"reference to array {value!r}, which is not in the archive")
            return arrays[name]
        if mark == _ESCAPE_MARK:
            if not isinstance(value, dict):
                raise ValueError("malformed escaped dict")
            return {k: _decode_node(v, arrays) for k, v in value.items()}
    return {k: _decode_node(v, arrays) for k, v in x.items()}


# --------------------------------------------------------------------------------------------------
# the store


class ResultStore:
    """Planning results in one SQLite file, safe for several processes and the threads of one.

    Args:
        path: the database file; ``None`` for :func:`default_store_path`. Parent folders are created.

    Attributes:
        path: the database file.
        recovered_from: always ``None`` (kept for compatibility: opening never moves a file; see
            :func:`repair_store`).

    Raises:
        StoreError: the path is a folder or not a regular file, the file is not an SQLite database,
            belongs to another application, is damaged, was written by a newer schema version, or
            cannot be opened at all. Nothing is created, renamed or written in these cases.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path).expanduser() if path is not None else default_store_path()
        self.recovered_from: Path | None = None
        # One re-entrant lock guards the connection, reads included: a read issued from another
        # thread while a transaction() is open would otherwise see its uncommitted rows.
        self._lock = threading.RLock()
        self._depth = 0
        check_store_path(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"{self.path}: cannot create the folder: {e}") from e
        self._conn: sqlite3.Connection | None = self._open()

    # ---- opening ---------------------------------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        # isolation_level=None: no implicit transactions, every write is an explicit BEGIN IMMEDIATE.
        conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False)
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        return conn

    def _open(self) -> sqlite3.Connection:
        # Checked before SQLite sees the file: SQLite would write into (or beside) any file.
        check_store_path(self.path)
        conn = None
        try:
            conn = self._connect()
            self._prepare(conn)
            return conn
        except sqlite3.DatabaseError as e:
            if conn is not None:
                conn.close()
            if getattr(e, "sqlite_errorcode", None) in (sqlite3.SQLITE_NOTADB, sqlite3.SQLITE_CORRUPT):
                raise StoreError(
                    f"{self.path}: a damaged store ({e}); nothing was changed: run 'cop-app store repair "
                    f"{self.path}' or use another --store"
                ) from e
            raise StoreError(f"{self.path}: cannot open the store: {e}") from e
        except BaseException:
            if conn is not None:
                conn.close()
            raise

    def _prepare(self, conn: sqlite3.Connection) -> None:
        """Check the schema version (touching nothing if it is unknown), switch to WAL, create tables."""
        version = self._read_version(conn)
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            logger.warning("%s: journal_mode is %s, not wal (file system without shared memory?)", self.path, mode)
        conn.execute("PRAGMA synchronous = NORMAL")
        if version == SCHEMA_VERSION:
            return
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = self._read_version(conn)  # another process may have created it meanwhile
            if version is None:
                conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
                for sql in _TABLES:
                    conn.execute(sql)
                conn.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def _read_version(self, conn: sqlite3.Connection) -> int | None:
        tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "schema_version" not in tables:
            foreign = sorted(t for t in tables if not t.startswith("sqlite_"))
            if foreign:
                raise StoreError(
                    f"{self.path}: an SQLite database but not a COP Studio result store (tables: {', '.join(foreign)})"
                )
            return None
        rows = conn.execute("SELECT version FROM schema_version").fetchall()
        if len(rows) != 1 or type(rows[0][0]) is not int:
            raise StoreError(f"{self.path}: schema_version table holds {rows!r}, expected one integer")
        version = rows[0][0]
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: written with store schema version {version}, this COP Studio reads up to "
                f"version {SCHEMA_VERSION}; upgrade cop-app or point {STORE_ENV_VAR} at another file"
            )
        if version < 1:
            raise StoreError(f"{self.path}: invalid store schema version {version}")
        return version

    # ---- lifetime --------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection; further calls raise :class:`StoreError`. Closing twice is harmless."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ResultStore({str(self.path)!r})"

    # ---- low level -------------------------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"{self.path}: the store is closed")
        return self._conn

    def _execute(self, sql: str, params: tuple = ()) -> sqlite3.Cursor:
        with self._lock:
            try:
                return self._connection().execute(sql, params)
            except sqlite3.Error as e:
                raise StoreError(f"{self.path}: {e} (in {sql.split()[0]} statement)") from e

    def _query(self, sql: str, params: tuple = ()) -> list[tuple]:
        with self._lock:
            try:
                return self._connection().execute(sql, params).fetchall()
            except sqlite3.Error as e:
                raise StoreError(f"{self.path}: {e} (in query)") from e

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Group several writes into one transaction: all of them are committed, or none.

        Nested use is allowed (as savepoints). The store's lock is held for the duration, so other
        threads of this process wait; other processes can still read the last committed state.

        Example:
            >>> with store.transaction():  # doctest: +SKIP
            ...     store.put_stage(key, "cop", result)
            ...     store.put_blob(key, "cop/trajectory", samples)
        """
        with self._lock:
            conn = self._connection()
            if self._depth:
                savepoint = f"sp{self._depth}"
                self._execute(f"SAVEPOINT {savepoint}")
                self._depth += 1
                try:
                    yield
                except BaseException:
                    self._execute(f"ROLLBACK TO {savepoint}")
                    self._execute(f"RELEASE {savepoint}")
                    raise
                else:
                    self._execute(f"RELEASE {savepoint}")
                finally:
                    self._depth -= 1
                return
            self._execute("BEGIN IMMEDIATE")
            self._depth = 1
            try:
                yield
                self._execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
            finally:
                self._depth = 0

    def checkpoint(self) -> None:
        """Copy the committed WAL content into the main file (passive: never waits for readers).

        Skipped inside a :meth:`transaction` (nothing is committed yet); a busy database is not an
        error (the next checkpoint catches up).
        """
        with self._lock:
            if self._depth or self._conn is None:
                return
            try:
                self._conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            except sqlite3.Error as e:  # pragma: no cover - a checkpoint is an optimisation
                logger.debug("%s: checkpoint skipped: %s", self.path, e)

    def _encode(self, payload: Mapping[str, Any], what: str) -> tuple[str, bytes | None]:
        try:
            return encode_payload(payload)
        except ValueError as e:
            raise StoreError(f"{self.path}: cannot store {what}: {e}") from e

    def _decode(self, doc: Any, arrays: Any, what: str) -> dict[str, Any]:
        try:
            return decode_payload(doc, arrays)
        except Exception as e:  # any failure to decode means a damaged row
            logger.error("%s: %s has an undecodable payload: %s: %s", self.path, what, type(e).__name__, e)
            raise StoreError(f"{self.path}: {what} has an undecodable payload ({type(e).__name__}: {e})") from e

    # ---- problems --------------------------------------------------------------------------------

    def put_problem(self, key: str, preset: Mapping[str, Any]) -> None:
        """Record a problem (its preset as a dict). Idempotent: the first record of a key is kept.

        The problem key hashes only what changes results, so presets that differ in name or
        description can share a key; the store keeps the first one it was given.
        """
        doc, arrays = self._encode(preset, f"problem {key!r}")
        name = preset.get("name")
        with self.transaction():
            self._execute(
                "INSERT INTO problems (key, name, created, doc, arrays) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (key) DO NOTHING",
                (key, str(name) if name is not None else key, time.time(), doc, arrays),
            )

    def get_problem(self, key: str) -> dict[str, Any] | None:
        """The preset dict stored for ``key``, or ``None``."""
        rows = self._query("SELECT doc, arrays FROM problems WHERE key = ?", (key,))
        return self._decode(rows[0][0], rows[0][1], f"problem {key!r}") if rows else None

    def list_problems(self) -> list[dict[str, Any]]:
        """All problems, oldest first, as ``{"key", "name", "created"}`` (``created``: Unix time, s)."""
        rows = self._query("SELECT key, name, created FROM problems ORDER BY created, key")
        return [{"key": k, "name": n, "created": c} for k, n, c in rows]

    # ---- stages ----------------------------------------------------------------------------------

    def put_stage(self, key: str, stage: str, payload: Mapping[str, Any]) -> None:
        """Store the result of one pipeline stage, replacing an earlier one, in one transaction."""
        self._upsert("stages", "stage", key, stage, payload, f"stage {stage!r} of problem {key!r}")
        self.checkpoint()

    def get_stage(self, key: str, stage: str) -> dict[str, Any] | None:
        """The stored result of ``stage`` for ``key``, or ``None``.

        Raises:
            StoreError: the row exists but its payload cannot be decoded (also logged).
        """
        rows = self._query("SELECT doc, arrays FROM stages WHERE key = ? AND stage = ?", (key, stage))
        return self._decode(rows[0][0], rows[0][1], f"stage {stage!r} of problem {key!r}") if rows else None

    def list_stages(self, key: str) -> list[str]:
        """Names of the stages stored for ``key``, sorted."""
        return [r[0] for r in self._query("SELECT stage FROM stages WHERE key = ? ORDER BY stage", (key,))]

    # ---- user Pareto points ----------------------------------------------------------------------

    def add_point(self, key: str, payload: Mapping[str, Any]) -> int:
        """Store a user Pareto point; returns its new id (ids increase and are never reused)."""
        doc, arrays = self._encode(payload, f"a point of problem {key!r}")
        with self.transaction():
            cursor = self._execute(
                "INSERT INTO points (key, created, doc, arrays) VALUES (?, ?, ?, ?)", (key, time.time(), doc, arrays)
            )
            point_id = cursor.lastrowid
        assert point_id is not None
        self.checkpoint()
        return int(point_id)

    def get_point(self, point_id: int) -> dict[str, Any] | None:
        """The payload of point ``point_id`` with ``"id"`` added, or ``None``.

        Raises:
            StoreError: the row exists but its payload cannot be decoded (also logged).
        """
        rows = self._query("SELECT key, doc, arrays FROM points WHERE id = ?", (int(point_id),))
        if not rows:
            return None
        key, doc, arrays = rows[0]
        return {**self._decode(doc, arrays, f"point {point_id} of problem {key!r}"), "id": int(point_id)}

    def list_points(self, key: str) -> list[dict[str, Any]]:
        """All points of ``key`` in id order, each payload with ``"id"`` added.

        Rows whose payload cannot be decoded are skipped with a logged warning (they stay in the file).
        """
        points = []
        rows = self._query("SELECT id, doc, arrays FROM points WHERE key = ? ORDER BY id", (key,))
        for point_id, doc, arrays in rows:
            try:
                payload = self._decode(doc, arrays, f"point {point_id} of problem {key!r}")
            except StoreError as e:
                logger.warning("skipping a damaged point: %s", e)
                continue
            points.append({**payload, "id": int(point_id)})
        return points

    def delete_point(self, point_id: int) -> bool:
        """Delete a point; returns whether it existed."""
        with self.transaction():
            cursor = self._execute("DELETE FROM points WHERE id = ?", (int(point_id),))
            return cursor.rowcount > 0

    # ---- named blobs -----------------------------------------------------------------------------

    def put_blob(self, key: str, name: str, payload: Mapping[str, Any]) -> None:
        """Store a named result (evaluation, trajectory, campaign entry), replacing an earlier one."""
        self._upsert("blobs", "name", key, name, payload, f"blob {name!r} of problem {key!r}")

    def _upsert(self, table: str, column: str, key: str, name: str, payload: Mapping[str, Any], what: str) -> None:
        """Insert or replace the row (key, name) of ``stages`` or ``blobs`` in one transaction."""
        doc, arrays = self._encode(payload, what)
        with self.transaction():
            self._execute(
                f"INSERT INTO {table} (key, {column}, updated, doc, arrays) VALUES (?, ?, ?, ?, ?) "
                f"ON CONFLICT (key, {column}) DO UPDATE SET updated = excluded.updated, doc = excluded.doc, "
                "arrays = excluded.arrays",
                (key, name, time.time(), doc, arrays),
            )

    def get_blob(self, key: str, name: str) -> dict[str, Any] | None:
        """The named result, or ``None``.

        Raises:
            StoreError: the row exists but its payload cannot be decoded (also logged).
        """
        rows = self._query("SELECT doc, arrays FROM blobs WHERE key = ? AND name = ?", (key, name))
        return self._decode(rows[0][0], rows[0][1], f"blob {name!r} of problem {key!r}") if rows else None

    def list_blobs(self, key: str, prefix: str = "") -> list[str]:
        """Names of the blobs of ``key`` that start with ``prefix``, sorted."""
        rows = self._query("SELECT name FROM blobs WHERE key = ? ORDER BY name", (key,))
        return [r[0] for r in rows if r[0].startswith(prefix)]


def check_store_path(path: Path) -> None:
    """Refuse a path that is not, and cannot become, a COP Studio store; touches nothing.

    Allowed: a missing file (its folder may be missing too), an empty regular file, or a regular
    file starting with the SQLite header (its tables are checked on open).

    Raises:
        StoreError: a folder, a device or other non-regular file, a file below a file, or a
            non-empty file that is not an SQLite database; the message names the path.
    """
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        for parent in path.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise StoreError(f"{path}: cannot be a store: {parent} is a file, not a folder") from None
                return
        return
    except NotADirectoryError:
        raise StoreError(f"{path}: cannot be a store: a part of the path is a file, not a folder") from None
    except OSError as e:
        raise StoreError(f"{path}: cannot be a store: {e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise StoreError(f"{path}: is a folder, not a store file; give a file path such as {path / 'results.sqlite'}")
    if not stat.S_ISREG(st.st_mode):
        raise StoreError(f"{path}: is not a regular file; refusing to use it as the store")
    if st.st_size > 0 and not _has_sqlite_header(path):
        raise StoreError(
            f"{path}: is not a COP Studio store (not an SQLite file); it was left untouched: give another --store"
        )


def _has_sqlite_header(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(_SQLITE_HEADER)) == _SQLITE_HEADER
    except OSError:
        return False


# --------------------------------------------------------------------------------------------------
# check, repair, export


_ROW_TABLES = {
    "problems": ("key", "name", "created", "doc", "arrays"),
    "stages": ("key", "stage", "updated", "doc", "arrays"),
    "points": ("id", "key", "created", "doc", "arrays"),
    "blobs": ("key", "name", "updated", "doc", "arrays"),
}
_PROBE_LIMIT = 10_000
"""Row ids probed one by one past a damaged page before giving up on a table."""


def _salvage_rows(conn: sqlite3.Connection, table: str) -> tuple[list[tuple], int]:
    """Every readable row of ``table`` (by rowid), and how many read failures were met.

    A damaged b-tree page makes a full scan fail part-way; rows after it are reached by seeking
    to the next rowid, probing one id at a time past the damage.
    """
    cols = ", ".join(_ROW_TABLES[table])
    rows: list[tuple] = []
    failures, last, probes, size = 0, 0, 0, 200
    while probes < _PROBE_LIMIT:
        try:
            batch = conn.execute(
                f"SELECT rowid, {cols} FROM {table} WHERE rowid > ? ORDER BY rowid LIMIT ?", (last, size)
            ).fetchall()
        except sqlite3.DatabaseError:
            if size > 1:  # the batch crossed the damage: read up to it one row at a time
                size = 1
                continue
            failures += 1
            probes += 1
            last += 1
            continue
        if not batch:
            break
        rows.extend(r[1:] for r in batch)
        last, probes, size = batch[-1][0], 0, 200
    return rows, failures


def _open_readonly(path: Path) -> sqlite3.Connection:
    check_store_path(path)
    if not path.is_file():
        raise StoreError(f"{path}: no such store")
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as e:
        raise StoreError(f"{path}: its SQLite structure is unreadable ({e}); nothing can be salvaged") from e
    foreign = sorted(t for t in tables if not t.startswith("sqlite_") and t not in {*_ROW_TABLES, "schema_version"})
    if foreign or "schema_version" not in tables:
        conn.close()
        raise StoreError(f"{path}: not a COP Studio result store (tables: {', '.join(sorted(tables)) or 'none'})")
    return conn


def _readable(path: Path) -> tuple[dict[str, list[tuple]], dict[str, list[str]], str]:
    """(rows that decode, per table; descriptions of damaged rows, per table; integrity_check text)."""
    conn = _open_readonly(path)
    try:
        try:
            integrity = "; ".join(r[0] for r in conn.execute("PRAGMA integrity_check(20)").fetchall())
        except sqlite3.DatabaseError as e:
            integrity = str(e)
        good: dict[str, list[tuple]] = {}
        bad: dict[str, list[str]] = {}
        for table in _ROW_TABLES:
            try:
                rows, failures = _salvage_rows(conn, table)
            except sqlite3.DatabaseError as e:
                rows, failures = [], 1
                bad.setdefault(table, []).append(f"table unreadable: {e}")
            if failures:
                bad.setdefault(table, []).append(f"{failures} unreadable row id(s) or page(s)")
            for row in rows:
                try:
                    decode_payload(row[-2], row[-1])
                    good.setdefault(table, []).append(row)
                except Exception as e:  # noqa: BLE001 - any failure to decode is a damaged row
                    bad.setdefault(table, []).append(f"{row[0]!r}/{row[1]!r}: {type(e).__name__}: {e}")
        return good, bad, integrity
    finally:
        conn.close()


def check_store(path: str | Path) -> dict[str, Any]:
    """What is readable in a store, without changing it.

    Returns:
        ``{"path", "ok", "integrity", "rows": {table: readable count}, "damaged": {table: [text]}}``;
        ``ok`` is true when SQLite's integrity check passes and every row decodes.

    Raises:
        StoreError: the file is not a COP Studio store, or its structure is unreadable.
    """
    good, bad, integrity = _readable(Path(path))
    return {
        "path": str(path),
        "ok": integrity == "ok" and not bad,
        "integrity": integrity,
        "rows": {t: len(good.get(t, [])) for t in _ROW_TABLES},
        "damaged": bad,
    }


def repair_store(path: str | Path) -> dict[str, Any]:
    """Copy every readable row into a fresh store at ``path``; the damaged file is moved aside.

    Returns:
        :func:`check_store`'s report of the damaged file plus ``"moved_to"`` (its new name).
    """
    path = Path(path)
    good, bad, integrity = _readable(path)
    fresh = path.with_name(f"{path.name}.repair-{os.getpid()}")
    for suffix in ("", *_SIDE_FILES):
        Path(f"{fresh}{suffix}").unlink(missing_ok=True)
    with ResultStore(fresh) as out, out.transaction():
        for table, cols in _ROW_TABLES.items():
            for row in good.get(table, []):
                marks = ", ".join("?" * len(cols))
                out._execute(f"INSERT OR REPLACE INTO {table} ({', '.join(cols)}) VALUES ({marks})", tuple(row))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    aside = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while aside.exists():
        n += 1
        aside = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
    os.replace(path, aside)
    for suffix in _SIDE_FILES:
        side = Path(f"{path}{suffix}")
        if side.exists():
            os.replace(side, Path(f"{aside}{suffix}"))
    os.replace(fresh, path)
    for suffix in _SIDE_FILES:
        Path(f"{fresh}{suffix}").unlink(missing_ok=True)
    logger.warning("%s: repaired; the damaged file is now %s", path, aside)
    return {
        "path": str(path),
        "ok": integrity == "ok" and not bad,
        "integrity": integrity,
        "rows": {t: len(good.get(t, [])) for t in _ROW_TABLES},
        "damaged": bad,
        "moved_to": str(aside),
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return {"dtype": str(x.dtype), "shape": list(x.shape), "data": x.tolist()}
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def export_store(path: str | Path, out: str | Path) -> dict[str, Any]:
    """Write every readable row of a store to one JSON file (arrays as ``{"dtype", "shape", "data"}``).

    Returns:
        :func:`check_store`'s report plus ``"out"``.
    """
    path, out = Path(path), Path(out)
    good, bad, integrity = _readable(path)
    doc: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "source": str(path)}
    for table, cols in _ROW_TABLES.items():
        items = []
        for row in good.get(table, []):
            item = dict(zip(cols[:-2], row[:-2], strict=True))
            item["payload"] = _jsonable(decode_payload(row[-2], row[-1]))
            items.append(item)
        doc[table] = items
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps(doc, allow_nan=True))
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"{out}: cannot write the export: {e.strerror or e}") from e
    return {
        "path": str(path),
        "ok": integrity == "ok" and not bad,
        "integrity": integrity,
        "rows": {t: len(good.get(t, [])) for t in _ROW_TABLES},
        "damaged": bad,
        "out": str(out),
    }
