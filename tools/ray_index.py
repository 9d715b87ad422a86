#!/usr/bin/env python3
"""Index a dataset over a Ray cluster: one Ray task per shard, then one merge.

Every node must see DATA, MODEL, the vlloc binary and the bundle directory at the same
paths (shared storage). Task I runs `vlloc index --shard I/N --bundle BUNDLES/shard-I` as a
subprocess, holding --cpus-per-shard CPUs (or one GPU and `--device cuda` with --gpu); Ray
retries a task whose worker or vlloc process died (--retries), and vlloc resumes the
unfinished bundle it left. When every shard has its bundle, the driver runs `vlloc merge
--index INDEX --model MODEL BUNDLES/shard-*`: one new generation, the same bytes as one
`vlloc index` run, with the buildings' question phrases encoded as `vlloc index` encodes them.
A shard that still fails after its retries is reported with its stderr's tail, and nothing
is merged; rerunning the same command redoes only the shards without a finished bundle.

    python tools/ray_index.py --data DATA --model MODEL --shards N --index INDEX
        [--bundles DIR] [--address auto|HOST:PORT] [--num-cpus C] [--cpus-per-shard K]
        [--gpu] [--retries R] [--vlloc PATH] [--batch B] [--view-mode M] [--dtype D]

Without --address a local Ray instance starts (--num-cpus CPUs, no dashboard, no usage
statistics); with it the script joins that cluster. Each shard's stderr is kept in
BUNDLES/logs/shard-I.log. Exit status: 0 merged, 1 merged with views that have no vector
(vlloc's partial), 2 a shard or the merge failed.

Test hook: VLLOC_RAY_TEST_KILL=I:MARKER makes the first attempt of shard I (the one that
finds no file MARKER, and creates it) stop vlloc at its `bundle-scan-written` failpoint, then
SIGKILL vlloc and its own Ray worker, so that Ray's retry and vlloc's resume are exercised.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# Nothing phones home: set before ray is imported (workers inherit it on a local instance).
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

TAIL_CHARS = 4000  # how much of a failed shard's stderr is shown
MAX_SHARDS = 65536  # vlloc's own bound on N


class ShardFailed(Exception):
    """vlloc exited with an error (status 2): a problem a retry would not fix."""


class ShardCrashed(Exception):
    """vlloc died of a signal (killed, out of memory): retried by Ray."""


def tail(path: Path, n: int = TAIL_CHARS) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - n))
            return f.read().decode("utf-8", "replace").strip()
    except OSError as e:
        return f"(no log: {e})"


def run_shard(argv: list[str], shard: int, log: str, kill: str | None) -> dict:
    """Body of one Ray task: run vlloc for one shard, return its JSON summary."""
    env = dict(os.environ)
    marker = None
    if kill:
        want, marker = kill.split(":", 1)
        if int(want) != shard or os.path.exists(marker):
            marker = None
        else:
            Path(marker).touch()
            env["VLLOC_FAILPOINT"] = "bundle-scan-written"
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as err:
        err.write(f"== {time.strftime('%Y-%m-%dT%H:%M:%S')} {' '.join(argv)}\n".encode())
        err.flush()
        if marker is None:
            proc = subprocess.run(argv, stdout=subprocess.PIPE, stderr=err, env=env)
            out, code = proc.stdout, proc.returncode
        else:
            child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
            for line in child.stderr:
                err.write(line)
                if b"failpoint" in line:
                    break
            err.write(b"== test hook: SIGKILL of vlloc and of this Ray worker\n")
            err.flush()
            child.kill()
            child.wait()
            os.kill(os.getpid(), signal.SIGKILL)
    if code < 0:
        raise ShardCrashed(f"shard {shard}: vlloc died of signal {-code}\n{tail(Path(log))}")
    if code not in (0, 1):
        raise ShardFailed(f"shard {shard}: vlloc exited with status {code}\n{tail(Path(log))}")
    lines = out.decode("utf-8", "replace").strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    summary["partial"] = code == 1
    return summary


def vlloc_index_argv(args: argparse.Namespace, shard: int, bundle: Path) -> list[str]:
    argv = [args.vlloc, "index", "--data", str(args.data), "--all", "--model", str(args.model),
            "--shard", f"{shard}/{args.shards}", "--bundle", str(bundle), "--json", "-q",
            "--batch", str(args.batch), "--dtype", args.dtype,
            "--threads", str(args.cpus_per_shard), "--workers", str(args.cpus_per_shard)]
    if args.view_mode:
        argv += ["--view-mode", args.view_mode]
    if args.gpu:
        argv += ["--device", "cuda"]
    return argv


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset directory every node sees")
    ap.add_argument("--model", type=Path, required=True, help="model directory every node sees")
    ap.add_argument("--shards", type=int, required=True, help="number of shards (tasks), N")
    ap.add_argument("--index", type=Path, required=True, help="index directory the merge commits to")
    ap.add_argument("--bundles", type=Path,
                    help="where the shards' bundles go (default INDEX.bundles beside the index)")
    ap.add_argument("--address", help="join this Ray cluster (auto, or HOST:PORT of its head)")
    ap.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (no --address)")
    ap.add_argument("--cpus-per-shard", type=int, default=1,
                    help="CPUs a task holds, and vlloc's --threads (default %(default)s)")
    ap.add_argument("--gpu", action="store_true",
                    help="each task holds one GPU and runs vlloc index --device cuda")
    ap.add_argument("--retries", type=int, default=3,
                    help="Ray retries of a task whose process died (default %(default)s)")
    ap.add_argument("--vlloc", default="vlloc", help="the vlloc binary (default: vlloc on PATH)")
    ap.add_argument("--batch", type=int, default=8, help="vlloc index --batch (default %(default)s)")
    ap.add_argument("--view-mode", help="vlloc index --view-mode (default: the model's)")
    ap.add_argument("--dtype", default="f32", choices=["f32", "f16"], help="vector type")
    args = ap.parse_args(argv)
    if not 1 <= args.shards <= MAX_SHARDS:
        ap.error(f"--shards {args.shards}: out of range 1 to {MAX_SHARDS}")
    if args.cpus_per_shard < 1 or args.retries < 0:
        ap.error("--cpus-per-shard must be at least 1 and --retries at least 0")
    if args.address and args.num_cpus is not None:
        ap.error("--num-cpus is for a local instance; a cluster's CPUs are its own")
    for name in ("data", "model"):
        if not getattr(args, name).is_dir():
            ap.error(f"--{name} {getattr(args, name)}: not a directory")
    # Absolute paths: the tasks run in other processes, on other nodes, in other directories.
    for name in ("data", "model", "index"):
        setattr(args, name, getattr(args, name).resolve())
    args.bundles = (args.bundles or args.index.with_name(args.index.name + ".bundles")).resolve()
    if os.sep in args.vlloc:
        args.vlloc = str(Path(args.vlloc).resolve())
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import ray  # imported here so that --help works without it

    if args.address:
        ray.init(address=args.address, log_to_driver=False)
    else:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False,
                 object_store_memory=100 * 1024 * 1024)
    task = ray.remote(run_shard).options(
        num_cpus=args.cpus_per_shard, num_gpus=1 if args.gpu else 0,
        max_retries=args.retries, retry_exceptions=[ShardCrashed])
    kill = os.environ.get("VLLOC_RAY_TEST_KILL")
    bundles = [args.bundles / f"shard-{i}" for i in range(args.shards)]
    logs = [args.bundles / "logs" / f"shard-{i}.log" for i in range(args.shards)]
    refs = {task.remote(vlloc_index_argv(args, i, b), i, str(logs[i]), kill): i
            for i, b in enumerate(bundles)}
    where = f"on {args.address}" if args.address else "on a local Ray instance"
    print(f"ray_index: {args.shards} shard task(s) {where}; bundles in {args.bundles}", flush=True)

    started, failed, partial, done = time.monotonic(), {}, False, 0
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        shard = refs[ready[0]]
        done += 1
        try:
            s = ray.get(ready[0])
            partial |= s["partial"]
            state = f"{s.get('views', 0)} views, {s.get('failed', 0)} failed, {s.get('seconds', 0):.1f} s"
            if s.get("resumed"):
                state += f", {s['resumed']} scan(s) resumed from an earlier attempt"
            if s.get("already_complete"):
                state += ", already complete"
        except ray.exceptions.RayTaskError as e:
            failed[shard] = str(e.cause if getattr(e, "cause", None) else e)
            state = "FAILED"
        except ray.exceptions.RayError as e:  # the worker died on every attempt
            failed[shard] = f"shard {shard}: {type(e).__name__}\n{tail(logs[shard])}"
            state = "FAILED"
        print(f"ray_index: {done}/{args.shards} done ({time.monotonic() - started:.0f} s): "
              f"shard {shard}: {state}", flush=True)
    if failed:
        for shard in sorted(failed):
            print(f"ray_index: shard {shard}/{args.shards} failed after up to {args.retries + 1} "
                  f"attempt(s) (log {logs[shard]}):\n{failed[shard][-TAIL_CHARS:]}",
                  file=sys.stderr)
        print(f"ray_index: {len(failed)} shard(s) failed; nothing merged. Rerun the same command "
              "to redo only them.", file=sys.stderr)
        return 2
    merge = [args.vlloc, "merge", "--index", str(args.index), "--model", str(args.model),
             "--json", *map(str, bundles)]
    print(f"ray_index: merging {len(bundles)} bundle(s) into {args.index}", flush=True)
    proc = subprocess.run(merge, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    sys.stderr.write(proc.stderr.decode("utf-8", "replace")[-TAIL_CHARS:])
    if proc.returncode not in (0, 1):
        print(f"ray_index: vlloc merge failed (status {proc.returncode}); the index is unchanged",
              file=sys.stderr)
        return 2
    sys.stdout.write(proc.stdout.decode("utf-8", "replace"))
    return 1 if partial or proc.returncode == 1 else 0


if __name__ == "__main__":
    sys.exit(main())
