"""The README's printed numbers come from `scripts/readme_numbers.py`: its parsing of the
README (quick), and, in the slow tier, a re-run against what the README says."""

import os
import subprocess
import sys

import pytest

from scripts import readme_numbers as rn


def test_the_readme_has_its_blocks_and_its_commands():
  text = rn.README.read_text()
  assert set(rn.blocks(text)) == {"main_job", "snippet"}
  assert rn.main_job_argv(text)[:1] == ["--dof"]
  assert "from_recipe(env)" in rn.python_block(text)
  assert all(rn.blocks(text).values()), "a block is empty: python -m scripts.readme_numbers --write"


def test_differences_compare_numbers_not_seconds():
  a = ["    success ever 0.75 | best 0.5", "(this project's 2-core CPU: 80 s)"]
  assert rn.differences(a, ["    success ever 0.75 | best 0.5", "(this project's 2-core CPU: 95 s)"]) == []
  assert rn.differences(a, ["    success ever 1.0 | best 0.5", a[1]])
  assert rn.differences(a, a[:1])


@pytest.mark.slow
def test_the_readmes_numbers_reproduce():
  proc = subprocess.run([sys.executable, "-m", "scripts.readme_numbers", "--check"], capture_output=True, text=True,
                        cwd=rn.ROOT, env=dict(os.environ), timeout=1800)
  assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
