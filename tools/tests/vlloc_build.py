"""The vlloc binary the Python tests run: the debug build first, since `make test` has just built
it (it has every probe and the failpoints); a release build may be older than the tests."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def vlloc_binary() -> Path | None:
    for profile in ("debug", "release"):
        exe = ROOT / "target" / profile / "vlloc"
        if exe.is_file():
            return exe
    return None
