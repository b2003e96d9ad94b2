"""Shared fixtures. Tests marked ``bpy`` need Blender as a Python module."""
from __future__ import annotations

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "test_addon" in item.nodeid or "test_sim_" in item.nodeid:
            item.add_marker(pytest.mark.bpy)


@pytest.fixture
def run_cli(capsys):
    """Run ``bathywarp ARGS`` in-process; returns (status, stdout, stderr)."""
    from bathywarp.cli import main

    def _run(*args: str):
        code = main(list(args))
        out = capsys.readouterr()
        return code, out.out, out.err

    return _run


SMALL_BLOCK = ["--format", "480x360", "--strips", "2", "--photos-per-strip", "4", "--samples", "8",
               "--also-dry", "--seed", "3"]


@pytest.fixture(scope="session")
def sim_block(tmp_path_factory):
    """A small rendered block (8 photos through water, 8 without), made once per test session.

    Set BATHYWARP_TEST_BLOCK to a folder to keep it between sessions.
    """
    from bathywarp.cli import main

    keep = os.environ.get("BATHYWARP_TEST_BLOCK")
    out = keep or str(tmp_path_factory.mktemp("block") / "sim")
    assert main(["simulate", out, *SMALL_BLOCK, "--json"]) == 0
    return out
