"""The README's commands are the ones CI and users run."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    ci_lines = [l for l in (ROOT / ".ci" / "run").read_text().splitlines() if l and not l.startswith(("#", "set ", "cd "))]
    assert len(ci_lines) == 1
    readme = (ROOT / "README.md").read_text()
    head = readme[: readme.index("**aircode-db**")]
    assert ci_lines[0] in head, "the README's test command and .ci/run differ"


def test_readme_starts_with_the_run_commands():
    lines = (ROOT / "README.md").read_text().splitlines()[:15]
    assert any("aircode-db serve" in l for l in lines)
    assert any("pytest" in l for l in lines)
