"""What a newcomer meets: fast help, generated docs that are up to date, clear messages."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from occsim.errors import OccsimError

ROOT = Path(__file__).resolve().parents[1]


def test_help_never_imports_tensorflow_or_pyarrow():
    # what keeps `occsim --help` quick: the heavy libraries load inside the commands that use them
    code = (
        "import sys; from occsim.cli import app; import typer; "
        "sys.argv=['occsim','--help']\ntry:\n  app()\nexcept SystemExit: pass\n"
        "assert 'tensorflow' not in sys.modules and 'pyarrow' not in sys.modules, 'heavy import'"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "convert" in run.stdout


def test_schemas_and_format_doc_are_generated_from_the_code():
    from occsim.datasets.schemas import expected_files

    for path, content in expected_files().items():
        assert path.read_text() == content, f"{path} is stale: run `make docs`"


def test_cli_reference_is_up_to_date():
    typer_cli = Path(sys.executable).with_name("typer")
    if not typer_cli.exists():
        pytest.skip("the typer command is not installed beside this Python")
    run = subprocess.run(
        [str(typer_cli), "occsim.cli", "utils", "docs", "--name", "occsim"], capture_output=True, text=True, check=True
    )
    assert (ROOT / "docs" / "cli.md").read_text().strip() == run.stdout.strip(), "docs/cli.md is stale: run `make docs`"


def test_missing_protos_get_one_message_that_says_how_to_install(monkeypatch):
    from occsim.womd import protos

    monkeypatch.setitem(sys.modules, "waymo_open_dataset", None)
    monkeypatch.setitem(sys.modules, "waymo_open_dataset.protos", None)
    with pytest.raises(OccsimError, match="pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7"):
        protos.scenario_pb2()
