"""The README's joint table is the joint table."""

from __future__ import annotations

from pathlib import Path

from mimicgrasp.core.joints import markdown_table

ROOT = Path(__file__).resolve().parents[1]


def test_readme_joint_table_is_current() -> None:
    assert markdown_table() in (ROOT / "README.md").read_text(encoding="utf-8")


def test_ci_runs_the_readme_test_command() -> None:
    assert "make test" in (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "make test" in (ROOT / "README.md").read_text(encoding="utf-8")
