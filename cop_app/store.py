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

**Corruption handling** loses nothing. A row whose payload cannot be decoded raises
:class:`StoreError` naming the key and stage (or point id, or blob name) and is logged;
:meth:`ResultStore.list_points` skips such rows with a warning. A file at the store path that is not
an SQLite database, or whose SQLite structure is corrupt, is never deleted: it is renamed aside to
``<name>.corrupt-<timestamp>`` (with its ``-wal``/``-shm`` side files, if any) and a fresh store is
started; :attr:`ResultStore.recovered_from` then holds the path it was moved to.

One :class:`ResultStore` may be shared by the threads of one process (one connection, guarded by a
lock); each process opens its own (do not carry an open store across ``fork``).
"""

from __future__ import annotations

import io
import json
import logging
import os
import sqlite3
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
    "decode_payload",
    "default_store_path",
    "encode_payload",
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
        recovered_from: where a damaged file found at ``path`` was moved to, or ``None``.

    Raises:
        StoreError: the file was written by a newer schema version, belongs to another application,
            or cannot be opened at all.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path).expanduser() if path is not None else default_store_path()
        self.recovered_from: Path | None = None
        # One re-entrant lock guards the connection, reads included: a read issued from another
        # thread while a transaction() is open would otherwise see its uncommitted rows.
        self._lock = threading.RLock()
        self._depth = 0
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
        if _is_foreign_file(self.path):
            # Checked before SQLite sees the file: on close SQLite would delete a side -wal file.
            self._move_aside("it does not start with the SQLite header")
        for attempt in range(3):
            conn = None
            try:
                conn = self._connect()
                self._prepare(conn)
                return conn
            except sqlite3.DatabaseError as e:
                if conn is not None:
                    conn.close()
                if getattr(e, "sqlite_errorcode", None) not in (sqlite3.SQLITE_NOTADB, sqlite3.SQLITE_CORRUPT):
                    raise StoreError(f"{self.path}: cannot open the store: {e}") from e
                if attempt == 2:
                    raise StoreError(f"{self.path}: still unreadable after moving the damaged file aside: {e}") from e
                if attempt == 0 and e.sqlite_errorcode == sqlite3.SQLITE_NOTADB and _has_sqlite_header(self.path):
                    # Another process has just replaced the file with a fresh store: open that one.
                    continue
                self._move_aside(str(e))
            except BaseException:
                if conn is not None:
                    conn.close()
                raise
        raise AssertionError("unreachable")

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

    def _move_aside(self, reason: str) -> None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        n = 1
        while aside.exists():
            n += 1
            aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}-{n}")
        try:
            os.replace(self.path, aside)
            for suffix in _SIDE_FILES:
                side = self.path.with_name(self.path.name + suffix)
                if side.exists():
                    os.replace(side, aside.with_name(aside.name + suffix))
        except FileNotFoundError:
            return  # another process moved it first
        except OSError as e:
            raise StoreError(f"{self.path}: damaged ({reason}) and cannot be moved aside: {e}") from e
        logger.warning(
            "%s is not a readable result store (%s); moved it to %s and started a fresh store", self.path, reason, aside
        )
        self.recovered_from = aside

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
        return self._decode(*rows[0], f"problem {key!r}") if rows else None

    def list_problems(self) -> list[dict[str, Any]]:
        """All problems, oldest first, as ``{"key", "name", "created"}`` (``created``: Unix time, s)."""
        rows = self._query("SELECT key, name, created FROM problems ORDER BY created, key")
        return [{"key": k, "name": n, "created": c} for k, n, c in rows]

    # ---- stages ----------------------------------------------------------------------------------

    def put_stage(self, key: str, stage: str, payload: Mapping[str, Any]) -> None:
        """Store the result of one pipeline stage, replacing an earlier one, in one transaction."""
        doc, arrays = self._encode(payload, f"stage {stage!r} of problem {key!r}")
        with self.transaction():
            self._execute(
                "INSERT INTO stages (key, stage, updated, doc, arrays) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (key, stage) DO UPDATE SET updated = excluded.updated, doc = excluded.doc, "
                "arrays = excluded.arrays",
                (key, stage, time.time(), doc, arrays),
            )

    def get_stage(self, key: str, stage: str) -> dict[str, Any] | None:
        """The stored result of ``stage`` for ``key``, or ``None``.

        Raises:
            StoreError: the row exists but its payload cannot be decoded (also logged).
        """
        rows = self._query("SELECT doc, arrays FROM stages WHERE key = ? AND stage = ?", (key, stage))
        return self._decode(*rows[0], f"stage {stage!r} of problem {key!r}") if rows else None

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
        doc, arrays = self._encode(payload, f"blob {name!r} of problem {key!r}")
        with self.transaction():
            self._execute(
                "INSERT INTO blobs (key, name, updated, doc, arrays) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (key, name) DO UPDATE SET updated = excluded.updated, doc = excluded.doc, "
                "arrays = excluded.arrays",
                (key, name, time.time(), doc, arrays),
            )

    def get_blob(self, key: str, name: str) -> dict[str, Any] | None:
        """The named result, or ``None``.

        Raises:
            StoreError: the row exists but its payload cannot be decoded (also logged).
        """
        rows = self._query("SELECT doc, arrays FROM blobs WHERE key = ? AND name = ?", (key, name))
        return self._decode(*rows[0], f"blob {name!r} of problem {key!r}") if rows else None

    def list_blobs(self, key: str, prefix: str = "") -> list[str]:
        """Names of the blobs of ``key`` that start with ``prefix``, sorted."""
        rows = self._query("SELECT name FROM blobs WHERE key = ? ORDER BY name", (key,))
        return [r[0] for r in rows if r[0].startswith(prefix)]


def _is_foreign_file(path: Path) -> bool:
    """A non-empty file that is not an SQLite database (an empty file is a valid empty database)."""
    try:
        return path.stat().st_size > 0 and not _has_sqlite_header(path)
    except OSError:
        return False


def _has_sqlite_header(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(_SQLITE_HEADER)) == _SQLITE_HEADER
    except OSError:
        return False
