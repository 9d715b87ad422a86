#!/usr/bin/env python3
"""Install the ONNX Runtime shared library that vlloc loads at run time.

The `ort` crate (2.0.0-rc.15, feature `load-dynamic`) needs ONNX Runtime 1.31.x. The library
comes from the PyPI `onnxruntime` wheel of that version, which ships
`onnxruntime/capi/libonnxruntime.so.<version>`: this script downloads the wheel with pip
(`pip download --no-deps`, nothing is installed into any Python environment), extracts that one
file to `<dest>/lib/` and adds a `libonnxruntime.so` link beside it.

Standard library only, so it runs on a fresh clone before any virtualenv exists:

    python3 tools/install_ort.py            # what `make ort` runs
    python3 tools/install_ort.py --check    # exit 1 unless the library is in place
    python3 tools/install_ort.py --gpu      # what `make ort-gpu` runs

--gpu takes the `onnxruntime-gpu` wheel instead (about 256 MB) and installs its ONNX Runtime
with the CUDA execution provider's libraries (libonnxruntime_providers_cuda.so and
libonnxruntime_providers_shared.so, which ONNX Runtime loads from its own directory) into
.deps/onnxruntime-gpu/lib/, where `vlloc index --device cuda` looks. The CUDA and cuDNN
libraries those load are not in the wheel: they come from the machine's CUDA install or the
nvidia-* wheels, found through the dynamic loader (LD_LIBRARY_PATH).

vlloc finds the result through its discovery order (src/model/runtime.rs): `ORT_DYLIB_PATH`,
then `.deps/onnxruntime/lib/` of this checkout.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

VERSION = "1.31.1"
# What the GPU build adds beside libonnxruntime (Linux names).
PROVIDER_LIBS = ["libonnxruntime_providers_shared.so", "libonnxruntime_providers_cuda.so"]
ROOT = Path(__file__).resolve().parent.parent


def lib_name(version: str) -> str:
    system = platform.system()
    if system == "Linux":
        return f"libonnxruntime.so.{version}"
    if system == "Darwin":
        return f"libonnxruntime.{version}.dylib"
    if system == "Windows":
        return "onnxruntime.dll"
    raise SystemExit(f"install_ort: unsupported platform {system}")


def link_name() -> str:
    return {"Linux": "libonnxruntime.so", "Darwin": "libonnxruntime.dylib"}.get(
        platform.system(), "onnxruntime.dll"
    )


def installed(dest: Path, version: str) -> bool:
    lib = dest / "lib" / lib_name(version)
    stamp = dest / "VERSION"
    return lib.is_file() and stamp.is_file() and stamp.read_text().strip() == version


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--version", default=VERSION, help="onnxruntime version (default %(default)s)")
    ap.add_argument(
        "--dest",
        type=Path,
        help="install directory (default .deps/onnxruntime, or .deps/onnxruntime-gpu with --gpu)",
    )
    ap.add_argument("--gpu", action="store_true",
                    help="the onnxruntime-gpu wheel: ONNX Runtime with its CUDA provider")
    ap.add_argument("--check", action="store_true", help="only check that it is installed")
    ap.add_argument("--force", action="store_true", help="reinstall even if present")
    args = ap.parse_args()
    package = "onnxruntime-gpu" if args.gpu else "onnxruntime"
    dest: Path = args.dest or ROOT / ".deps" / package
    extras = PROVIDER_LIBS if args.gpu else []

    if installed(dest, args.version) and not args.force:
        print(f"install_ort: ONNX Runtime {args.version} already at {dest / 'lib'}")
        return 0
    if args.check:
        print(f"install_ort: ONNX Runtime {args.version} is not installed at {dest}; run `make {'ort-gpu' if args.gpu else 'ort'}`")
        return 1

    with tempfile.TemporaryDirectory(prefix="vlloc-ort-") as tmp:
        cmd = [
            sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
            "--disable-pip-version-check", "-q", "-d", tmp, f"{package}=={args.version}",
        ]
        print("install_ort:", " ".join(cmd[2:]))
        subprocess.run(cmd, check=True)
        wheels = sorted(Path(tmp).glob(package.replace("-", "_") + "-*.whl"))
        if not wheels:
            raise SystemExit(f"install_ort: pip downloaded no {package} wheel")
        want = lib_name(args.version)
        with zipfile.ZipFile(wheels[0]) as zf:
            # The library itself last: it is what `installed` and vlloc look for.
            for name in [*extras, want]:
                members = [n for n in zf.namelist() if n.startswith("onnxruntime/capi/") and n.endswith(name)]
                if not members:
                    raise SystemExit(f"install_ort: {wheels[0].name} has no onnxruntime/capi/{name}")
                (dest / "lib").mkdir(parents=True, exist_ok=True)
                target = dest / "lib" / name
                part = target.with_suffix(target.suffix + ".part")
                with zf.open(members[0]) as src, open(part, "wb") as out:
                    shutil.copyfileobj(src, out)
                os.chmod(part, 0o755)
                os.replace(part, target)
            target = dest / "lib" / want
        link = dest / "lib" / link_name()
        if link.name != want:
            if link.is_symlink() or link.exists():
                link.unlink()
            try:
                link.symlink_to(want)
            except OSError:
                shutil.copyfile(target, link)
        (dest / "VERSION").write_text(args.version + "\n")
        print(f"install_ort: installed {target} (from {wheels[0].name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
