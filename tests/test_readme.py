"""The README's quick start and CI stay in step: .ci/run runs the README's test command verbatim."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_ci_runs_the_readme_test_command():
    blocks = re.findall(r"```sh\n(.*?)\n```", (ROOT / "README.md").read_text(), re.S)
    quick = blocks[:2]
    assert len(quick) == 2, "the quick start is exactly two commands"
    run_cmd, test_cmd = quick
    assert "pytest" in test_cmd and "pytest" not in run_cmd
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd.strip() in [line.strip() for line in ci]
