"""Durable storage for a run folder through pyarrow's filesystem layer (s3://, gs://, file://, ...).

Jobs write to a local ``output_dir`` (atomic Parquet shards, sqlite MLflow store); the pipeline
mirrors that folder to ``storage_uri`` after every stage and restores it from there when a new
machine (a fresh head node) starts the same pipeline, so nothing depends on one node's disk.
Ray Train checkpoints go to the URI directly (Ray Train speaks pyarrow filesystems itself).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from .errors import InputError


def _resolve(uri: str) -> tuple[pafs.FileSystem, str]:
    try:
        return pafs.FileSystem.from_uri(uri)
    except (pa.ArrowInvalid, ValueError, OSError) as e:
        raise InputError(f"storage_uri {uri!r}: not a filesystem URI pyarrow can open ({e})") from None


def exists(uri: str, relative: str = "") -> bool:
    fs, root = _resolve(uri)
    return fs.get_file_info(f"{root}/{relative}".rstrip("/")).type != pafs.FileType.NotFound


def upload(local_dir: Path, uri: str) -> None:
    """Copy ``local_dir`` (recursively) to ``uri``; files already there are overwritten."""
    fs, root = _resolve(uri)
    fs.create_dir(root, recursive=True)
    pafs.copy_files(str(Path(local_dir).resolve()), root, source_filesystem=pafs.LocalFileSystem(), destination_filesystem=fs)


def download(uri: str, local_dir: Path) -> None:
    fs, root = _resolve(uri)
    Path(local_dir).mkdir(parents=True, exist_ok=True)
    pafs.copy_files(root, str(Path(local_dir).resolve()), source_filesystem=fs, destination_filesystem=pafs.LocalFileSystem())


@contextmanager
def atomic_path(path: Path) -> Iterator[str]:
    """A temporary name next to ``path`` to write to; renamed onto ``path`` when the block ends
    without error (so a reader or a crash never sees half a file), removed otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
