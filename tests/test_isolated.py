"""Run the tests marked ``isolated`` in one fresh interpreter (see conftest.py for why)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import ISOLATED_CHILD, PROJECT_DIR


def test_isolated_tests_pass_in_a_fresh_interpreter():
    if os.environ.get(ISOLATED_CHILD):
        pytest.skip("this is the child interpreter")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "isolated",
         "tests/test_physics.py", "tests/test_rigid.py"],
        env={**os.environ, ISOLATED_CHILD: "1"}, cwd=PROJECT_DIR, capture_output=True, text=True,
    )
    print(r.stdout[-4000:])
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "8 passed" in r.stdout, r.stdout[-2000:]
