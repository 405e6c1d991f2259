"""Safe files: SHA-256 checksums written at save and verified at load, and atomic writes.

A checkpoint whose parameter file had bytes flipped on disk used to load without complaint
and plan garbage. Every artifact now carries checksums in the `sha256sum` text format
("<hex digest>  <relative path>" per line), so `sha256sum -c` checks them too:

* a folder (an orbax checkpoint step or an exported planner): `<folder>/SHA256SUMS` lists
  every file below it;
* a single file (a behavior policy): `<file>.sha256` next to it.

Loading verifies them and raises `ChecksumError` (a ValueError) naming the file whose
bytes changed. An artifact without its sums file cannot be verified and is refused with
`UnverifiedError` (a ValueError naming it) unless the caller accepts it on purpose:
`allow_unverified=True` on the load functions, `--allow_unverified` on the entry points
that load checkpoints; it then loads with a warning. Sums of an artifact known to be good
are written with `write_folder_sums` / `write_file_sum`.

Every file the project writes goes through `atomic_path` / `write_atomic`: it is built
under a temporary name beside its target and moved onto it with `os.replace`, so a killed
run leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator

from absl import logging

SUMS_FILE = "SHA256SUMS"
SUFFIX = ".sha256"


class ChecksumError(ValueError):
    """A saved file's bytes do not match the SHA-256 recorded when it was written."""


class UnverifiedError(ValueError):
    """An artifact has no sums file, so its bytes cannot be verified; refused by default."""


# How to accept an unverified checkpoint folder on purpose, in Python and on the command line.
FOLDER_HINT = (
    "pass allow_unverified=True to load it anyway (--allow_unverified on the command line of "
    "experiments.evaluate, sweep, demo, train and reproduce)"
)


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # Some filesystems cannot fsync a directory; the data is still there.
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = False) -> Iterator[str]:
    """Yields a temporary path beside `path`; on success moves it onto `path` atomically.

    Usage: `with atomic_path(p) as tmp: write(tmp)`. The temporary file is
    `.<name>.tmp-<pid>` in `path`'s folder; it is removed if the block raises (also on
    KeyboardInterrupt), and an existing file at `path` stays intact until the replace.

    Args:
      path: the final file path.
      fsync: flush the file and its folder to disk before / after the replace (datasets).

    Raises:
      FileNotFoundError: `path`'s folder does not exist.
    """
    path = os.path.abspath(os.fspath(path))
    directory, name = os.path.split(path)
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"Cannot write {path!r}: directory {directory!r} does not exist.")
    tmp = os.path.join(directory, f".{name}.tmp-{os.getpid()}")
    try:
        yield tmp
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    if fsync:
        _fsync(directory)


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Writes `data` (text, or bytes) to `path` atomically (`atomic_path`)."""
    with atomic_path(path) as tmp:
        if isinstance(data, bytes):
            with open(tmp, "wb") as f:
                f.write(data)
        else:
            with open(tmp, "w", newline="") as f:
                f.write(data)


def sha256_file(path: str) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _files_below(folder: str) -> list[str]:
    out = []
    for root, _, files in os.walk(folder):
        for name in files:
            rel = os.path.relpath(os.path.join(root, name), folder)
            if rel != SUMS_FILE:
                out.append(rel)
    return sorted(out)


def _parse(path: str) -> dict[str, str]:
    sums = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.rstrip("\n")
            if not line:
                continue
            digest, sep, rel = line.partition("  ")
            if not sep or len(digest) != 64:
                raise ChecksumError(
                    f"{path}: line {n} is {line!r}; expected '<64 hex digits>  <path>'."
                )
            sums[rel] = digest
    return sums


def _check(path: str, digest: str, sums_path: str) -> None:
    got = sha256_file(path)
    if got != digest:
        raise ChecksumError(
            f"{path} is damaged: its SHA-256 is {got}, expected {digest} (from {sums_path})."
        )


def write_folder_sums(folder: str) -> str:
    """Writes `<folder>/SHA256SUMS` for every file below `folder`; returns its path."""
    lines = [f"{sha256_file(os.path.join(folder, rel))}  {rel}\n" for rel in _files_below(folder)]
    path = os.path.join(folder, SUMS_FILE)
    write_atomic(path, "".join(lines))
    return path


def verify_folder(folder: str, allow_unverified: bool = False) -> bool:
    """Checks every file listed in `<folder>/SHA256SUMS`.

    Args:
      folder: a checkpoint step or exported planner folder.
      allow_unverified: accept a folder without a sums file (with a warning) instead of
        refusing it.

    Returns:
      True if verified; False (with a warning) if the folder has no sums file and
      `allow_unverified`.

    Raises:
      UnverifiedError: the folder has no sums file and not `allow_unverified`.
      ChecksumError: a listed file is missing or its bytes changed (the error names it).
    """
    path = os.path.join(folder, SUMS_FILE)
    if not os.path.isfile(path):
        if not allow_unverified:
            raise UnverifiedError(
                f"{folder} has no {SUMS_FILE}, so its files cannot be verified; refusing to "
                f"load it. If you trust it, {FOLDER_HINT}, or write its sums with "
                "rdm_jax.integrity.write_folder_sums."
            )
        logging.warning("%s has no %s: its files cannot be verified.", folder, SUMS_FILE)
        return False
    for rel, digest in _parse(path).items():
        f = os.path.join(folder, rel)
        if not os.path.isfile(f):
            raise ChecksumError(f"{f} is listed in {path} but missing.")
        _check(f, digest, path)
    return True


def write_file_sum(path: str) -> str:
    """Writes `<path>.sha256` for one file; returns its path."""
    out = path + SUFFIX
    write_atomic(out, f"{sha256_file(path)}  {os.path.basename(path)}\n")
    return out


def verify_file(path: str, allow_unverified: bool = False) -> bool:
    """Checks one file against `<path>.sha256`.

    Args:
      path: the file (a behavior policy).
      allow_unverified: accept a file without its `.sha256` (with a warning) instead of
        refusing it.

    Returns:
      True if verified; False (with a warning) if there is no sums file and
      `allow_unverified`.

    Raises:
      UnverifiedError: there is no `<path>.sha256` and not `allow_unverified`.
      ChecksumError: the file's bytes changed (the error names the file).
    """
    sums_path = path + SUFFIX
    if not os.path.isfile(sums_path):
        if not allow_unverified:
            raise UnverifiedError(
                f"{path} has no {os.path.basename(sums_path)} beside it, so it cannot be "
                "verified; refusing to load it. If you trust it, pass allow_unverified=True to "
                "load it anyway, or write its sum with rdm_jax.integrity.write_file_sum."
            )
        logging.warning("%s has no %s file: it cannot be verified.", path, SUFFIX)
        return False
    sums = _parse(sums_path)
    digest = sums.get(os.path.basename(path))
    if digest is None:
        raise ChecksumError(f"{sums_path} has no entry for {os.path.basename(path)!r}.")
    _check(path, digest, sums_path)
    return True
