"""Shared by the Python tools' tests: the vlloc processes they start keep their ONNX Runtime
session cache (`.ort` entries of the tests' temporary models) in a temporary directory, as the
Rust tests do under target/, not in the user's cache directory; and onnxruntime, imported by the
tests themselves, starts with its telemetry off (see the tools' ORT_DISABLE_TELEMETRY)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")


@pytest.fixture(autouse=True, scope="session")
def _ort_cache_in_a_temporary_directory(tmp_path_factory):
    saved = os.environ.get("VLLOC_ORT_CACHE")
    os.environ["VLLOC_ORT_CACHE"] = str(tmp_path_factory.mktemp("ort-cache"))
    yield
    if saved is None:
        os.environ.pop("VLLOC_ORT_CACHE", None)
    else:
        os.environ["VLLOC_ORT_CACHE"] = saved
