"""Session-wide test settings."""

import os
import tempfile


def pytest_configure(config):
    # the reference returns' cache (workers/references.py) of this session's runs, and of the `tmcl`
    # processes and Ray workers they start, in a folder of its own rather than the user's ~/.cache
    os.environ.setdefault("TMCL_CACHE_DIR", tempfile.mkdtemp(prefix="tmcl-test-cache-"))
