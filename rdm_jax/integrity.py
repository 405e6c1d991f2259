"""SHA-256 checksums of saved artifacts, written at save and verified at load.

A checkpoint whose parameter file had bytes flipped on disk used to load without complaint
and plan garbage. Every artifact now carries checksums in the `sha256sum` text format
("<hex digest>  <relative path>" per line), so `sha256sum -c` checks them too:

* a folder (an orbax checkpoint step or an exported planner): `<folder>/SHA256SUMS` lists
  every file below it;
* a single file (a behavior policy): `<file>.sha256` next to it.

Loading verifies them and raises `ChecksumError` (a ValueError) naming the file whose
bytes changed. An artifact saved before checksums existed (no sums file) loads with a
warning.
"""

from __future__ import annotations

import hashlib
import os

from absl import logging

SUMS_FILE = "SHA256SUMS"
SUFFIX = ".sha256"


class ChecksumError(ValueError):
    """A saved file's bytes do not match the SHA-256 recorded when it was written."""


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
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.writelines(lines)
    os.replace(tmp, path)
    return path


def verify_folder(folder: str) -> bool:
    """Checks every file listed in `<folder>/SHA256SUMS`.

    Returns:
      True if verified; False (with a warning) if the folder has no sums file.

    Raises:
      ChecksumError: a listed file is missing or its bytes changed (the error names it).
    """
    path = os.path.join(folder, SUMS_FILE)
    if not os.path.isfile(path):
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
    tmp = f"{out}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(f"{sha256_file(path)}  {os.path.basename(path)}\n")
    os.replace(tmp, out)
    return out


def verify_file(path: str) -> bool:
    """Checks one file against `<path>.sha256` (True; False with a warning if absent).

    Raises:
      ChecksumError: the file's bytes changed (the error names the file).
    """
    sums_path = path + SUFFIX
    if not os.path.isfile(sums_path):
        logging.warning("%s has no %s file: it cannot be verified.", path, SUFFIX)
        return False
    sums = _parse(sums_path)
    digest = sums.get(os.path.basename(path))
    if digest is None:
        raise ChecksumError(f"{sums_path} has no entry for {os.path.basename(path)!r}.")
    _check(path, digest, sums_path)
    return True
