"""The README's examples work: the code blocks marked ``<!-- readme-test -->`` are run as
they are (bash blocks with the installed ``relaynav`` command), and its links resolve."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
BLOCKS = re.findall(r"<!-- readme-test -->\n```(bash|python)\n(.*?)```", README, re.S)


def test_the_readme_has_tested_examples_of_both_kinds():
    assert {lang for lang, _ in BLOCKS} == {"bash", "python"} and len(BLOCKS) >= 3


@pytest.mark.parametrize("lang, code", BLOCKS, ids=[f"{lang}-{i}" for i, (lang, _) in enumerate(BLOCKS)])
def test_readme_example_runs(lang, code, tmp_path):
    env = dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    cmd = ["bash", "-euo", "pipefail", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
    p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, f"README {lang} example failed:\n{code}\n--- stderr:\n{p.stderr[-3000:]}"
    if lang == "bash":
        assert p.stderr == "", f"the commands are quiet on success, got:\n{p.stderr}"
        assert '"status": "converged"' in p.stdout
    else:
        assert "converged" in p.stdout  # the examples print their run's status


def test_readme_links_resolve():
    links = re.findall(r"\]\(([^)#:]+)\)", README)
    assert "docs/method.md" in links and "LICENSE" in links
    for link in links:
        assert (ROOT / link).exists(), f"README links to {link}, which is not in the repository"


def test_readme_names_no_missing_document():
    # the method is documented in the repository, not in a file it does not hold
    assert "planning-math" not in README
