"""Compiled CasADi functions: C code generation, the on-disk library cache and its integrity check.

One module for every compiled function of the app: the flight (:mod:`cop_app.core.flight`) and the
EKF (:mod:`cop_app.estimation.functions`). A function ``fn`` of a cache key ``key`` lives in
``cache_dir()/cop_{key}_{fn.name()}.so`` with a ``.sha256`` sidecar holding the library's SHA-256,
written after the library (both by atomic rename). A library is loaded only when it matches its
sidecar (:func:`library_intact`): ``dlopen`` of a truncated shared object can kill the process with
SIGBUS instead of raising.

A cache key is the caller's hash of everything that shapes the generated code; it must include
:func:`compiler_flags` and a :func:`source_hash` of the modules that build the expression graph, so an
edit or other flags never reuse a stale library.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

import casadi as ca
import platformdirs

from cop_app.lifetime import run_with_parent

__all__ = [
    "DEFAULT_CFLAGS",
    "cache_dir",
    "checksum_path",
    "compile_function",
    "compiler_flags",
    "have_compiler",
    "library_intact",
    "library_path",
    "load_libraries",
    "source_hash",
]

log = logging.getLogger(__name__)

DEFAULT_CFLAGS = "-O3 -march=native -fno-math-errno"
"""C compiler flags of the generated code (``$COP_STUDIO_CFLAGS`` overrides them).

-O3 everywhere (paper preset, one bench run each: F_Pi/F_Theta gradients 21.2 ms at -O2, 16.4 ms at
-O3; 30 perturbed flights 22.3 and 20.7 ms). -fno-math-errno only lets sqrt compile to one
instruction: no value changes (unlike -ffast-math, which would)."""

COMPILE_TIMEOUT_S = 1800
"""Longest a single compiler run may take (the flight's reverse-mode libraries take minutes)."""


def cache_dir() -> Path:
    """Compiled-library cache: ``$COP_STUDIO_CACHE`` or the user cache directory."""
    env = os.environ.get("COP_STUDIO_CACHE")
    return Path(env) if env else platformdirs.user_cache_path("cop-studio") / "casadi"


def compiler_flags() -> str:
    """The C compiler flags in use: ``$COP_STUDIO_CFLAGS`` or :data:`DEFAULT_CFLAGS` (part of every key)."""
    return os.environ.get("COP_STUDIO_CFLAGS", DEFAULT_CFLAGS)


def have_compiler() -> bool:
    """A C compiler (``$CC`` or ``cc``) is on the PATH."""
    return shutil.which(os.environ.get("CC", "cc")) is not None


def source_hash(paths: Iterable[Path]) -> str:
    """16 hex digits of SHA-256 over the bytes of ``paths`` (in order): the source part of a key."""
    h = hashlib.sha256()
    for path in paths:
        h.update(Path(path).resolve().read_bytes())
    return h.hexdigest()[:16]


def library_path(key: str, name: str, directory: Path | None = None) -> Path:
    """Where function ``name`` of cache key ``key`` is kept (default folder: :func:`cache_dir`)."""
    return (cache_dir() if directory is None else Path(directory)) / f"cop_{key}_{name}.so"


def checksum_path(lib: Path) -> Path:
    """The SHA-256 sidecar of a library."""
    return lib.with_suffix(".sha256")


def library_intact(lib: Path) -> bool:
    """True if the library exists and matches the checksum written when it was built.

    Loading a truncated shared object can kill the process (SIGBUS) instead of raising, so the
    file is checked before ``dlopen`` (about 2 ms for the flight's whole set).
    """
    side = checksum_path(lib)
    try:
        return lib.is_file() and side.read_text().strip() == hashlib.sha256(lib.read_bytes()).hexdigest()
    except OSError:
        return False


def compile_function(fn: ca.Function, key: str, directory: Path) -> Path:
    """Generate C for one function, compile it with the system C compiler (:func:`compiler_flags`),
    and place the library and its checksum sidecar in ``directory`` (atomic renames: concurrent
    builders never see a half-written library). Returns the library's path.

    Raises:
        subprocess.SubprocessError: the compiler failed or timed out.
        OSError: the folder is not writable.
    """
    lib = library_path(key, fn.name(), directory)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        name = f"cop_{key}_{fn.name()}.c"
        cg = ca.CodeGenerator(name, {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        cc = os.environ.get("CC", "cc")
        out = Path(tmp) / lib.name
        cmd = [cc, *compiler_flags().split(), "-fPIC", "-shared", "-o", str(out), str(Path(tmp) / name), "-lm"]
        run_with_parent(cmd, timeout_s=COMPILE_TIMEOUT_S)  # a killed build leaves no compiler running
        digest = hashlib.sha256(out.read_bytes()).hexdigest()
        os.replace(out, lib)
        side = Path(tmp) / "sha256"
        side.write_text(digest)
        os.replace(side, checksum_path(lib))
    return lib


def load_libraries(
    key: str, names: Iterable[str], build: Callable[[], Iterable[ca.Function]] | None = None
) -> tuple[dict[str, ca.Function], str] | None:
    """Compiled functions ``names`` of ``key``: from the cache when every library is intact, else
    (with ``build``, returning the symbolic functions, and a C compiler) compiled now.

    Returns:
        ``(functions, mode)`` with mode ``"compiled-cached"`` or ``"compiled-built"``; None when no
        usable library could be had (the caller falls back to CasADi's virtual machine).
    """
    directory = cache_dir()
    libs = {n: library_path(key, n, directory) for n in names}
    for attempt in ("cached", "built"):
        try:
            if attempt == "built":
                if build is None or not have_compiler():
                    return None
                directory.mkdir(parents=True, exist_ok=True)
                for fn in build():
                    compile_function(fn, key, directory)
            if all(library_intact(lib) for lib in libs.values()):
                return {n: ca.external(n, str(lib)) for n, lib in libs.items()}, f"compiled-{attempt}"
        except (subprocess.SubprocessError, OSError, RuntimeError) as exc:
            log.warning("compiled library for %s unusable (%s)", key, exc)
    return None
