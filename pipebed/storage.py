"""Where results live: a local folder, or a folder at any fsspec URL (object storage).

Shared by the engine (the store) and the server (where jobs write, what it serves); it imports
neither, so a worker loads it before the engine (and Numba) are imported.

A place is a :class:`pathlib.Path` when it is local (a path, or a ``file://`` URL: a shared POSIX
file system is local to each host that mounts it), and a :class:`Location` otherwise
(``s3://bucket/prefix`` through s3fs, ``gs://``, ``memory://`` in tests, ...). A ``Location``
offers the few path operations the store and the server use, so both handle either kind the same
way. Credentials and endpoints are fsspec's configuration, read by every process that opens the
place (``FSSPEC_S3='{"endpoint_url": ...}'``, the ``AWS_*`` variables, ``~/.config/fsspec``):
nothing secret travels with a job.

Never torn, as for local stores (``engine/store.py``): a local folder is made beside its place and
renamed into it, and a file is written to a temporary name and renamed over the old one. Object
storage has no rename, but it writes each object whole: a reader gets the old object or the new
one, never a part (S3's strong read-after-write consistency; a multipart upload appears when it
completes). The commit of a store is therefore its root ``zarr.json``, which carries the
consolidated metadata of the whole hierarchy: it is written last, after every chunk and every
array's own metadata, when a store is made (:func:`commit`) and each time frames are published.
A checkpoint is one object, put once it is complete (:func:`write_whole`).
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path, PurePath, PurePosixPath
from typing import IO, Any

import fsspec
import zarr

ROOT_METADATA = "zarr.json"
"""The object written last: the store's root metadata, with the consolidated metadata."""
OPTIONS = {"use_listings_cache": False}
"""Every process sees what others write (a worker's new objects, the server's deletions): no
file system instance may answer from a listing it remembers."""


class Location:
    """A file or folder at a URL of a file system that is not local (object storage)."""

    def __init__(self, url: str, fs: fsspec.AbstractFileSystem | None = None,
                 path: str | None = None) -> None:
        self.url = url.rstrip("/")
        if fs is None or path is None:
            fs, path = fsspec.core.url_to_fs(self.url, **OPTIONS)
        self.fs, self.path = fs, path.rstrip("/")

    def __truediv__(self, other: str | PurePath) -> Location:
        part = PurePosixPath(other).as_posix()
        return Location(f"{self.url}/{part}", self.fs, f"{self.path}/{part}")

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"Location({self.url!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Location) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    @property
    def name(self) -> str:
        return self.url.rsplit("/", 1)[-1]

    def exists(self) -> bool:
        return bool(self.fs.exists(self.path))

    def is_file(self) -> bool:
        return bool(self.fs.isfile(self.path))

    def is_dir(self) -> bool:
        return bool(self.fs.isdir(self.path))

    def iterdir(self) -> list[Location]:
        return [self / PurePosixPath(p).name
                for p in self.fs.ls(self.path, detail=False)]

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to do: object storage has no folders, only keys."""

    def open(self, mode: str = "rb") -> IO[Any]:
        return self.fs.open(self.path, mode)

    def read_bytes(self) -> bytes:
        return bytes(self.fs.cat_file(self.path))

    def write_bytes(self, data: bytes) -> None:
        """One object, put whole."""
        self.fs.pipe_file(self.path, data)

    def write_text(self, text: str) -> None:
        self.write_bytes(text.encode())


Place = Path | Location
"""A local path or a remote location."""


def location(where: str | Path | Location) -> Place:
    """The place named by a path or a URL: a ``Path`` where it is local (``file://`` too)."""
    if isinstance(where, Path | Location):
        return where
    scheme, sep, rest = str(where).partition("://")
    if not sep:
        return Path(where)
    if scheme in ("file", "local"):
        return Path(rest)
    return Location(str(where))


def zarr_store(where: str | Path | Location, read_only: bool = False) -> str | zarr.abc.store.Store:
    """What zarr and xarray open: the path of a local store, an fsspec store for a URL."""
    place = location(where)
    if isinstance(place, Path):
        return str(place)
    return zarr.storage.FsspecStore.from_url(place.url, storage_options=OPTIONS,
                                             read_only=read_only)


def staging(final: Place) -> Path:
    """The local folder a new store is made in, before :func:`commit` puts it at ``final``:
    beside it for a local place (a creation killed earlier leaves one, removed here), a
    temporary folder for a remote one."""
    if isinstance(final, Location):
        return Path(tempfile.mkdtemp(prefix="pipebed-store-"))
    for stale in final.parent.glob(f".{final.name}.*.partial"):
        shutil.rmtree(stale, ignore_errors=True)
    return final.with_name(f".{final.name}.{os.getpid()}.partial")


def commit(staged: Path, final: Place) -> None:
    """Put the store made in ``staged`` at ``final``, replacing what was there. Locally a
    rename; remotely the old store is removed (its root metadata first, so that readers see no
    store rather than a mixed one), then every object is put, the root ``zarr.json`` last."""
    if isinstance(final, Path):
        if final.exists():
            shutil.rmtree(final)
        staged.rename(final)
        return
    remove(final)
    files = sorted(p for p in staged.rglob("*") if p.is_file())
    root = staged / ROOT_METADATA
    final.fs.pipe({(final / p.relative_to(staged)).path: p.read_bytes()
                   for p in files if p != root})
    (final / ROOT_METADATA).write_bytes(root.read_bytes())
    shutil.rmtree(staged)


def remove(where: Place) -> None:
    """Delete a store or a job's folder, if there: a remote store's root metadata first."""
    if isinstance(where, Path):
        if where.exists():
            shutil.rmtree(where)
        return
    root = where / ROOT_METADATA
    if root.exists():
        where.fs.rm_file(root.path)
    if where.exists():
        where.fs.rm(where.path, recursive=True)


def write_whole(target: Place, write: Callable[[IO[bytes]], None]) -> None:
    """A file that readers see whole or not at all, with what ``write`` writes into it: locally
    a temporary file, synced, then renamed over the old one; remotely one object put once it is
    complete."""
    if isinstance(target, Location):
        buffer = io.BytesIO()
        write(buffer)
        target.write_bytes(buffer.getvalue())
        return
    target.parent.mkdir(exist_ok=True)
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial")
    with partial.open("wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, target)


def lock_path(folder: Place) -> Path:
    """The file a job's writer locks: in its folder where that is local (a shared POSIX file
    system locks across hosts), else in the host's temporary folder (object storage has no
    locks; the attempt fencing of the server keeps two attempts apart across hosts)."""
    if isinstance(folder, Path):
        return folder / "lock"
    digest = hashlib.sha256(folder.url.encode()).hexdigest()[:24]
    return Path(tempfile.gettempdir()) / "pipebed-locks" / digest


def read_key(root: Location, key: str) -> bytes | list[str] | None:
    """What the server answers for ``key`` of a remote store: an object's bytes, a folder's
    names, or None when there is neither. A key that climbs out of the store is refused."""
    parts = [p for p in key.split("/") if p]
    if any(p in (".", "..") for p in parts):
        raise PermissionError(f"{key!r} leaves the store")
    target = root / "/".join(parts) if parts else root
    try:
        return target.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        pass
    names = sorted(p.name for p in target.iterdir()) if target.is_dir() else None
    return names or None
