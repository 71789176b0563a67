"""Offline results on disk (Riccati gains, DM fits), keyed by what defines them and checked on every load.

* :func:`fingerprint` hashes the typed objects a computation depends on (dataclasses, numpy arrays, tensors,
  numbers, strings, containers), field by field, so a key cannot forget a field.
* :class:`Cache` stores each value with a CRC-32 of its bytes (v2 entries; v1 entries, checked by SHA-256, are
  still read); a missing, unreadable, truncated or damaged entry is recomputed and replaced atomically with one
  warning line on stderr, never used. CRC-32 detects the damage a cache meets (truncation, flipped bits) and
  costs a fraction of a cryptographic hash's work per byte, which matters for entries of a GB (a 40 m KF gain).
* :func:`write_atomic` writes through a temporary file in the same directory and a rename, so a reader (or a
  concurrent sweep job computing the same entry) never sees half a file.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import tempfile
import zlib
from typing import Any, Callable

import numpy as np
import torch

from .arguments import ArgumentError

_MAGIC = b"aotorch-cache-v2 "            # + crc32 hex of the payload
_MAGIC_V1 = b"aotorch-cache-v1 "         # + sha256 hex of the payload (read only)


class _Crc32:
    """hashlib-like running CRC-32 (zlib)."""

    def __init__(self, data: bytes = b""):
        self.value = zlib.crc32(data)

    def update(self, chunk) -> None:
        self.value = zlib.crc32(chunk, self.value)

    def hexdigest(self) -> str:
        return f"{self.value:08x}"


def _encode(obj: Any, h) -> None:
    """Feed a canonical, type-tagged encoding of ``obj`` to the hash ``h``."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"<{type(obj).__qualname__}>".encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _encode(getattr(obj, f.name), h)
    elif isinstance(obj, torch.Tensor):
        _encode(obj.detach().cpu().numpy(), h)
    elif isinstance(obj, np.ndarray):
        h.update(f"<array {obj.dtype.str} {obj.shape}>".encode())
        h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, bool) or obj is None:
        h.update(f"<{obj!r}>".encode())
    elif isinstance(obj, int):
        h.update(f"<int {obj}>".encode())
    elif isinstance(obj, float):
        h.update(f"<float {obj.hex() if math.isfinite(obj) else obj}>".encode())
    elif isinstance(obj, str):
        h.update(f"<str {len(obj)}>".encode() + obj.encode())
    elif isinstance(obj, (list, tuple)):
        h.update(f"<seq {len(obj)}>".encode())
        for item in obj:
            _encode(item, h)
    elif isinstance(obj, dict):
        h.update(f"<dict {len(obj)}>".encode())
        for key in sorted(obj, key=str):
            _encode(key, h)
            _encode(obj[key], h)
    else:
        raise TypeError(f"cannot fingerprint a {type(obj).__name__}")


def fingerprint(*objects: Any) -> str:
    """SHA-256 hex digest of the objects (dataclasses field by field, arrays by their bytes)."""
    h = hashlib.sha256()
    for obj in objects:
        _encode(obj, h)
    return h.hexdigest()


def write_atomic(path: str, data: bytes, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename.

    Raises OSError (the path in its message) when the directory cannot be written; nothing is left behind.
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):       # name the file the caller asked for, not the temporary one
            raise OSError(err.errno, err.strerror, path) from None
        raise


def write_json_atomic(path: str, data: Any) -> None:
    """JSON (sorted keys, indented) written with :func:`write_atomic`."""
    write_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def warn(message: str) -> None:
    print(f"aotorch: warning: {message}", file=sys.stderr, flush=True)


def notice(message: str) -> None:
    """One line on stderr before a long offline computation (what it computes, about how long)."""
    print(f"aotorch: {message}", file=sys.stderr, flush=True)


def announced(message: str, compute: Callable[[], Any]) -> Callable[[], Any]:
    """``compute`` that first prints ``message`` (for :meth:`Cache.get`: only a miss computes)."""
    def run():
        notice(message)
        return compute()
    return run


USER_CACHE = "user"                # sim.cache_dir's default: the per-user cache folder below
# no "$" here: the text reaches --help, which Hydra renders as a string.Template
USER_CACHE_DOC = "env AOTORCH_CACHE_DIR, else XDG_CACHE_HOME/aotorch, else ~/.cache/aotorch"


def cache_directory(setting: str | None) -> str | None:
    """The folder of ``sim.cache_dir``: None (no cache), ``"user"`` (the one per-user folder, shared by the CLI,
    the API and every working directory: $AOTORCH_CACHE_DIR, else $XDG_CACHE_HOME/aotorch, else ~/.cache/aotorch)
    or a path (``~`` expanded)."""
    if setting is None:
        return None
    if setting != USER_CACHE:
        return os.path.expanduser(setting)
    if os.environ.get("AOTORCH_CACHE_DIR"):
        return os.path.expanduser(os.environ["AOTORCH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "aotorch")


class Cache:
    """A directory of checksummed results, ``<directory>/<prefix>-<key[:20]>.pt``.

    Each file is ``_MAGIC + crc32(payload) + " " + key + newline + payload``, payload = ``torch.save(value)``.

    Parameters
    ----------
    cache_dir : where entries live (kept as ``directory``); None disables caching (every call computes).

    Raises
    ------
    ArgumentError
        ``cache_dir`` exists and is not a directory, or cannot be created or written.
    """

    def __init__(self, cache_dir: str | None):
        self.directory = directory = cache_dir
        if directory is None:
            return
        if os.path.exists(directory) and not os.path.isdir(directory):
            raise ArgumentError("cache_dir", f"{directory!r} is a file, not a directory")
        try:
            os.makedirs(directory, exist_ok=True)
            fd, probe = tempfile.mkstemp(dir=directory, prefix=".probe-")
            os.close(fd)
            os.unlink(probe)
        except OSError as err:
            raise ArgumentError("cache_dir", f"{directory!r} cannot be written ({err.strerror or err})") from None

    def path(self, prefix: str, key: str) -> str:
        return os.path.join(self.directory, f"{prefix}-{key[:20]}.pt")

    def load(self, prefix: str, key: str) -> Any:
        """The stored value, or None when the entry is missing or fails its checks (with a warning line)."""
        path = self.path(prefix, key)
        if not os.path.exists(path):
            return None
        try:
            # one open file: an entry replaced meanwhile (rename) does not change what this descriptor reads, so
            # the bytes loaded are the bytes checked; the payload is hashed and loaded in place, never copied
            with open(path, "rb") as f:
                header = f.readline().rstrip(b"\n")
                magic = next((m for m in (_MAGIC, _MAGIC_V1) if header.startswith(m)), None)
                digest, stored_key = header[len(magic):].split(b" ") if magic else (b"", b"")
                h = hashlib.sha256() if magic == _MAGIC_V1 else _Crc32()
                ours = stored_key.decode() == key
                if ours:                               # a foreign header is rejected without reading the payload
                    for chunk in iter(lambda: f.read(1 << 24), b""):
                        h.update(chunk)
                if not ours or h.hexdigest() != digest.decode():
                    warn(f"cache entry {path} is damaged (checksum or key mismatch): recomputing it")
                    return None
                f.seek(len(header) + 1)
                return torch.load(f, map_location="cpu", weights_only=True)
        except (OSError, ValueError, RuntimeError, EOFError, UnicodeDecodeError) as err:
            warn(f"cache entry {path} cannot be read ({err}): recomputing it")
            return None

    def store(self, prefix: str, key: str, value: Any) -> None:
        buf = io.BytesIO()
        torch.save(value, buf)
        payload = buf.getvalue()
        header = _MAGIC + _Crc32(payload).hexdigest().encode() + b" " + key.encode() + b"\n"
        write_atomic(self.path(prefix, key), header + payload)

    def get(self, prefix: str, key: str, compute: Callable[[], Any]) -> tuple[Any, bool]:
        """(value, hit): the stored value when its checks pass, else compute() stored for next time."""
        if self.directory is None:
            return compute(), False
        value = self.load(prefix, key)
        if value is not None:
            return value, True
        value = compute()
        self.store(prefix, key, value)
        return value, False
