"""tools/ray_index.py on a local Ray instance of 2 CPUs, with the tiny CLIP fixture and the vlloc
binary that `cargo test` builds (with its failpoints): the merged index of the shard tasks is
the same as one `vlloc index` run over the same synthetic buildings, also when a task is
killed on its first attempt and Ray retries it; a shard that fails every attempt is named with
its stderr and nothing is merged.

"The same" is what tests/it/shard.rs checks: the files under vectors/ byte for byte, and every
catalog row of every table compared as values, leaving out only the columns that record when
a run happened and its summary. The SQLite file's bytes are not compared.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from vlloc_build import vlloc_binary  # tools/tests is on pytest's path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "ray_index.py"
TINY = ROOT / "tests" / "fixtures" / "tiny-clip"
VOLATILE = {"ingested_at", "created_at", "started_at", "committed_at", "summary"}

ray = pytest.importorskip("ray", reason="Ray is not installed (make venv-ray)")




VLLOC = vlloc_binary()
pytestmark = pytest.mark.skipif(VLLOC is None, reason="no vlloc binary built (cargo test)")


def vlloc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(VLLOC), *args], capture_output=True, text=True, timeout=300)


def shard_of(scan: str, n: int) -> int:
    return int.from_bytes(hashlib.sha256(scan.encode()).digest()[:8], "big") % n


def dump(index: Path) -> dict:
    """The vector files' bytes and the catalog's rows (the module docstring's definition)."""
    out = {}
    for f in sorted((index / "vectors").rglob("*")):
        if f.is_file():
            out[f"file {f.relative_to(index)}"] = hashlib.sha256(f.read_bytes()).hexdigest()
    db = sqlite3.connect(f"file:{index / 'catalog.sqlite'}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        for t in tables:
            cols = [r[1] for r in db.execute(f"PRAGMA table_info('{t}')") if r[1] not in VOLATILE]
            listed = ", ".join(cols)
            out[f"table {t}"] = db.execute(f"SELECT {listed} FROM {t} ORDER BY {listed}").fetchall()
    finally:
        db.close()
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Three synthetic buildings and their reference index (one `vlloc index` run)."""
    root = tmp_path_factory.mktemp("ray")
    data = root / "data"
    r = vlloc("synth", "--out", str(data), "--scans", "3", "--seed", "5", "--width", "128")
    assert r.returncode == 0, r.stderr
    scans = (data / "connectivity" / "scans.txt").read_text().split()
    reference = root / "reference"
    r = vlloc("index", "--data", str(data), "--all", "--model", str(TINY), "--index",
              str(reference), "--batch", "4", "-q")
    assert r.returncode == 0, r.stderr
    want = dump(reference)
    assert sum(1 for k in want if k.startswith("file ")) == len(scans) == 3
    assert want["table views"], "the dump reads the rows"
    return root, data, scans, want


def ray_index(root: Path, data: Path, index: str, shards: int, env: dict | None = None,
              model: Path = TINY) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), "--data", str(data), "--model", str(model),
           "--shards", str(shards), "--index", str(root / index), "--num-cpus", "2",
           "--vlloc", str(VLLOC), "--batch", "4", "--retries", "2"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root,
                          env={**os.environ, **(env or {})})


def test_the_merged_shards_are_the_bytes_of_one_run(world):
    root, data, scans, want = world
    r = ray_index(root, data, "two", 2)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2/2 done" in r.stdout and "merging 2 bundle(s)" in r.stdout, r.stdout
    assert dump(root / "two") == want


def test_a_task_killed_on_its_first_attempt_is_retried_and_resumed(world):
    root, data, scans, want = world
    # The shard to kill must hold a scan, so that vlloc reaches its bundle-scan-written failpoint.
    victim = next(shard_of(s, 3) for s in scans)
    marker = root / "killed-once"
    r = ray_index(root, data, "three", 3, env={"VLLOC_RAY_TEST_KILL": f"{victim}:{marker}"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert marker.exists(), "the first attempt ran the hook"
    log = (root / "three.bundles" / "logs" / f"shard-{victim}.log").read_text()
    assert "failpoint bundle-scan-written reached" in log, log
    assert "test hook: SIGKILL" in log, log
    assert log.count("== 20") == 2, f"two attempts of shard {victim}:\n{log}"
    assert "3/3 done" in r.stdout, r.stdout
    assert f"shard {victim}: " in r.stdout and "resumed from an earlier attempt" in r.stdout, r.stdout
    assert dump(root / "three") == want


def test_a_shard_failing_every_attempt_is_named_and_nothing_is_merged(world, tmp_path):
    root, data, scans, want = world
    not_a_model = tmp_path / "not-a-model"
    not_a_model.mkdir()
    r = ray_index(root, data, "failed", 2, model=not_a_model)
    assert r.returncode == 2, r.stdout + r.stderr
    for shard in (0, 1):
        assert f"shard {shard}/2 failed" in r.stderr, r.stderr
    assert "is missing" in r.stderr and str(not_a_model) in r.stderr, "vlloc's own message"
    assert "nothing merged" in r.stderr, r.stderr
    assert not (root / "failed").exists(), "no index written"
