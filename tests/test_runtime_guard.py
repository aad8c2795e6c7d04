"""The suite's own guard (tests/conftest.py): an unmarked test that starts a part of the runtime fails in
its own name, and a Popen subclass made while one ran (Ray's ConsolePopen, made when Ray is first imported)
refuses nothing once that test is over."""

from __future__ import annotations

import subprocess

import conftest
import pytest


def test_an_unmarked_test_that_starts_a_ray_node_fails_naming_itself():
    assert subprocess.Popen is conftest._GuardedPopen  # this test is unmarked: the guard is on
    with pytest.raises(pytest.fail.Exception, match=r"test_runtime_guard\.py::.* starts a Ray node \(gcs_server"):
        subprocess.Popen(["/nonexistent/gcs_server", "--x"])
    subprocess.run(["true"], check=True)  # anything else starts


def test_a_subclass_made_during_an_unmarked_test_refuses_nothing_after_it():
    class Later(conftest._GuardedPopen):  # as Ray's ConsolePopen, when Ray is first imported in such a test
        pass

    running = list(conftest._UNMARKED)
    conftest._UNMARKED.clear()  # as once that test is over (or under a test marked runtime)
    try:
        with pytest.raises(FileNotFoundError):  # past the guard: the (missing) program itself is what fails
            Later(["/nonexistent/gcs_server", "--x"])
    finally:
        conftest._UNMARKED[:] = running
