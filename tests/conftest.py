"""Suite-wide set-up: keep the CT-model cache inside the test run (hermetic, nothing left in ~/.cache)."""

import os
import tempfile

import pytest


@pytest.fixture(autouse=True, scope="session")
def _ct_cache_dir():
    with tempfile.TemporaryDirectory(prefix="ugrt-test-ct-cache-") as d:
        old = os.environ.get("UGRT_CACHE_DIR")
        os.environ["UGRT_CACHE_DIR"] = d
        yield d
        if old is None:
            os.environ.pop("UGRT_CACHE_DIR", None)
        else:
            os.environ["UGRT_CACHE_DIR"] = old
