"""Atomic writes: an interrupted writer leaves the old file, two writers never mix, and every
writer in the package goes through the helper."""

import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from gefu_sim.atomic import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text

PACKAGE = Path(__file__).resolve().parents[1] / "gefu_sim"


def leftovers(folder: Path, keep: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != keep)


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "table.csv"
    atomic_write_text(path, "old\n")
    for exc in (KeyboardInterrupt, RuntimeError):
        with pytest.raises(exc):
            with atomic_open(path) as fh:
                fh.write("new, half")
                raise exc()
        assert path.read_text() == "old\n" and leftovers(tmp_path, "table.csv") == []
    with atomic_open(path) as fh:
        fh.write("new\n")
    assert path.read_text() == "new\n"
    assert oct(path.stat().st_mode & 0o777) != oct(0o600)  # not mkstemp's private mode


def test_a_killed_writer_leaves_the_old_file_intact(tmp_path):
    path = tmp_path / "big.bin"
    atomic_write_bytes(path, b"old")
    script = f"""
import os, signal
from gefu_sim.atomic import atomic_path
with atomic_path({str(path)!r}) as tmp:
    with open(tmp, "wb") as fh:
        fh.write(b"x" * 1_000_000)
        fh.flush()
        os.kill(os.getpid(), signal.SIGKILL)  # a crash mid-write: no cleanup runs
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert r.returncode == -9
    assert path.read_bytes() == b"old"  # the half file, if any, is under a temporary name
    assert all(name.startswith(".big.") for name in leftovers(tmp_path, "big.bin"))


def test_two_writers_to_one_name_never_produce_a_mixed_file(tmp_path):
    path = tmp_path / "shared.json"
    contents = [bytes([65 + k]) * 200_000 for k in range(2)]
    atomic_write_bytes(path, contents[0])
    seen, stop = set(), threading.Event()

    def writer(data: bytes) -> None:
        for _ in range(40):
            atomic_write_bytes(path, data)

    def reader() -> None:
        while not stop.is_set():
            seen.add(path.read_bytes())

    threads = [threading.Thread(target=writer, args=(c,)) for c in contents]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert seen <= set(contents) and path.read_bytes() in contents
    assert leftovers(tmp_path, "shared.json") == []


def test_atomic_path_keeps_the_suffix_for_libraries_that_read_it(tmp_path):
    with atomic_path(tmp_path / "figure.png") as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path and tmp.name.startswith(".figure.")
        tmp.write_bytes(b"png")
    assert (tmp_path / "figure.png").read_bytes() == b"png"


# Writes that bypass the helper: in-place text/bytes writes, renames, files opened for writing.
DIRECT = re.compile(r"\.write_text\(|\.write_bytes\(|os\.replace\(|\bopen\([^)]*[\"'][wx]b?[\"']")
# Library writers that take a path: each must be handed the helper's temporary (named tmp).
LIBRARY = re.compile(r"savefig\(|imwrite\(|save_file\(|h5py\.File\([^)]*\"w\"|av\.open\([^)]*mode=\"w\"|\.save\(tmp")


def test_every_writer_in_the_package_goes_through_the_helper():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if path.name == "atomic.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if DIRECT.search(code) or (LIBRARY.search(code) and "tmp" not in code):
                offenders.append(f"{path.relative_to(PACKAGE)}:{n}: {line.strip()}")
    assert not offenders, "write through gefu_sim.atomic:\n" + "\n".join(offenders)
