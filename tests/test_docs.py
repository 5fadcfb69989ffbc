"""The documents are true and stand alone: docs/API.md's joint table is the joint table and
the README's table of the default the evaluation report, generated pages are what their
commands write, every document they name exists, nothing points outside the repository, and
the two commands do what they say."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from mimicgrasp.core.joints import markdown_table
from mimicgrasp.core.reward import SETTINGS
from mimicgrasp.trainer.config import PRESETS
from mimicgrasp.trainer.evaluate import runs_page

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
README_MAX_BYTES = 11 * 1024


def _tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files", *patterns], cwd=ROOT, capture_output=True, text=True, check=True)
    return [ROOT / p for p in out.stdout.split()]


def test_api_joint_table_is_current() -> None:
    assert markdown_table() in (ROOT / "docs" / "API.md").read_text(encoding="utf-8")


def test_readme_is_for_users_and_short() -> None:
    assert len(README.encode("utf-8")) <= README_MAX_BYTES


def _eval_rows() -> dict[str, dict[str, str]]:
    """reports/EVAL.md's rows by label: {column: cell}."""
    rows: dict[str, dict[str, str]] = {}
    header: list[str] = []
    for line in (ROOT / "reports" / "EVAL.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| |"):
            header = cells
        elif line.startswith("| ") and len(cells) == len(header):
            rows[cells[0]] = dict(zip(header, cells, strict=True))
    return rows


def test_readme_headline_table_is_the_evaluation_reports() -> None:
    """Each figure of the README's table of the default is reports/EVAL.md's, rounded."""
    rows = _eval_rows()

    def sim(label: str) -> str:
        return f"{float(rows[label]['Sim'].rstrip('%')):.1f}%".replace("100.0%", "100%")

    def hold(label: str) -> str:
        return rows[label]["hold success"]

    def pen(labels: list[str]) -> str:
        return " / ".join(rows[x]["max penetration mm"] for x in labels) + " mm"

    expected = {
        "spheres": ["sphere, learned"],
        "cubes / cylinders": ["cube, learned", "cylinder, learned"],
        "lambda 0.3 / 1.2": ["lambda 0.3, learned", "lambda 1.2, learned"],
        "short / long / mixed hands": ["short hand, learned", "long hand, learned", "mixed hand, learned"],
        "the same hands, as served": [
            "short hand, the planner",
            "long hand, the planner",
            "mixed hand, the planner",
        ],
        "the report's six other hands": [
            "every other hand, from above",
            "every other hand, the planner's approach",
        ],
    }
    table = README.split("## The default policy", 1)[1].split("\n\n", 2)[1]
    found = 0
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        labels = next(v for k, v in expected.items() if cells[0].startswith(k))
        assert cells[1:] == [" / ".join(map(sim, labels)), " / ".join(map(hold, labels)), pen(labels)], line
        found += 1
    assert found == len(expected)


def test_runs_page_is_generated_from_the_logs() -> None:
    assert (ROOT / "docs" / "RUNS.md").read_text() == runs_page(ROOT / "reports" / "logs"), "run `make runs`"
    page = runs_page(ROOT / "reports" / "logs")
    for log in sorted((ROOT / "reports" / "logs").glob("*.csv")):
        assert f"| {log.stem} |" in page, f"{log.name} is not on the runs page"


def test_bench_page_is_written_by_bench_all(tmp_path: Path) -> None:
    """bench/all.py --out writes the page that docs/BENCH.md is (one section, measured here)."""
    out = tmp_path / "BENCH.md"
    run = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "all.py"), "--sections", "core", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    page = out.read_text()
    head = page.split("```\n", 1)[0]
    assert (ROOT / "docs" / "BENCH.md").read_text().startswith(head)
    body = page.split("```\n", 1)[1]
    assert body.startswith("# bench/all.py, ") and "\n## core (bench/core.py)\n" in body
    assert re.search(r"mj_step with the hand in contact: [0-9.]+ us", body)
    assert run.stdout.strip() == body.removesuffix("```\n").strip()  # printed as written


def test_every_document_named_exists() -> None:
    texts = [README, *(p.read_text() for p in _tracked("docs/*.md", "client/README.md"))]
    named = set().union(
        *(re.findall(r"`?((?:docs|reports|policies)/[A-Za-z0-9_./-]+\.(?:md|png))", t) for t in texts)
    )
    missing = sorted(n for n in named if not (ROOT / n).exists())
    assert not missing


_OUTSIDE = re.compile(r"\.\./shared|(?<![\w.])shared/METHOD|/work/|seed/000_")


def test_nothing_points_outside_the_repository() -> None:
    files = _tracked(
        "*.md", "*.py", "*.toml", "*.mjs", "*.yml", "*.yaml", "Makefile", "Dockerfile", ".ci/run"
    )
    pointing = [
        f"{p.relative_to(ROOT)}:{n}"
        for p in files
        if p.name != "test_docs.py"
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if _OUTSIDE.search(line)
    ]
    assert not pointing


# Names of training runs: the logs in reports/logs/ that are neither a preset nor a reward
# setting. They are lineage, kept in docs/TRAINING.md, the generated docs/RUNS.md and the
# shipped policies' own metadata, never in code.
_RUN_NAMES = sorted(
    {p.stem for p in (ROOT / "reports" / "logs").glob("*.csv")} - set(PRESETS) - set(SETTINGS), key=len
)
_RUN_NAME = re.compile(r"(?<![\w.-])(?:" + "|".join(map(re.escape, reversed(_RUN_NAMES))) + r")(?![\w.-])")


def test_no_run_names_in_code() -> None:
    files = [p for p in _tracked("*.py", "*.mjs", "Makefile", "*.toml") if p.name != "test_docs.py"]
    named = [
        f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
        for p in files
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if _RUN_NAME.search(line)
    ]
    assert not named


def test_ci_runs_make_test_from_the_repository_root(tmp_path: Path) -> None:
    """.ci/run, started from elsewhere, runs `make test` in the repository root and fails with
    it (a `make` on PATH that records how it was called and fails)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    record = tmp_path / "called"
    (bin_dir / "make").write_text(f'#!/bin/sh\necho "$PWD $*" > {record}\nexit 3\n')
    (bin_dir / "make").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:/usr/bin:/bin"}
    run = subprocess.run([str(ROOT / ".ci" / "run")], cwd=tmp_path, env=env, capture_output=True, timeout=30)
    assert run.returncode == 3
    assert record.read_text().split() == [str(ROOT), "test"]


def test_make_test_says_which_system_packages_to_install(tmp_path: Path) -> None:
    """Where it cannot install them (no apt-get on PATH here), `make system-deps` stops and
    names the missing package and the command."""
    empty = tmp_path / "bin"
    empty.mkdir()
    run = subprocess.run(
        ["/usr/bin/make", "-s", "system-deps"],
        cwd=ROOT,
        env={"PATH": str(empty), "HOME": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode != 0
    assert "chromium" in run.stderr and "apt-get install" in run.stderr
    # With the packages there (this machine, its PATH), it does nothing and succeeds.
    ok = subprocess.run(["make", "-s", "system-deps"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and ok.stdout == ""


def test_make_serve_installs_the_server_alone_where_it_is_asked_to_listen() -> None:
    """`make serve` (dry run, as if pyproject.toml had changed): its venv gets '.[server]'
    only, no trainer (torch) and no dev tools, and the server listens on HOST:PORT."""
    run = subprocess.run(
        ["make", "-n", "-W", "pyproject.toml", "serve", "PORT=8123", "HOST=0.0.0.0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    installs = [
        line for line in run.stdout.splitlines() if "pip install" in line and "--upgrade pip" not in line
    ]
    assert installs and all(line.endswith("-e '.[server]'") for line in installs), installs
    assert ".venv-serve/bin/mimicgrasp-server --host 0.0.0.0 --port 8123" in run.stdout
    assert "http://0.0.0.0:8123/" in run.stdout


def test_the_readmes_core_example_runs() -> None:
    code = README.split("\n## The simulation core\n", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    sim, held, pen = run.stdout.split()
    assert float(sim) >= 0.9 and held == "True" and float(pen) <= 2.0  # the lambda 0.75 cube, held
