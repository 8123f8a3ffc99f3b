"""The README documents the schema as the code defines it, and CI runs the README's test command."""

from pathlib import Path

from typer.testing import CliRunner

from pipeline.cli import app

REPO = Path(__file__).resolve().parents[1]


def test_readme_schema_section_is_current():
    readme = (REPO / "README.md").read_text()
    begin = readme.index("<!-- schema:begin")
    body = readme[readme.index("-->", begin) + 3: readme.index("<!-- schema:end -->")].strip()
    current = CliRunner().invoke(app, ["schema"]).output.strip()
    assert body == current, "README schema section is stale: paste the output of `mob-builder schema`"


def test_ci_runs_the_readme_test_command_with_shared_required():
    readme = (REPO / "README.md").read_text()
    command = "make test"
    assert f"\n{command}" in readme.split("```")[1]  # the second of the two commands first in the README
    ci = (REPO / ".ci" / "run").read_text()
    assert f"MOB_REQUIRE_SHARED=1 {command}" in ci
