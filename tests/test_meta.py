"""Meta-tests that keep the API and the README honest."""

import inspect
import re
import shlex
from pathlib import Path

import pytest

import hydrapos.physics.operating_point as operating_point
import hydrapos.physics.orifice as orifice
import hydrapos.physics.pipes as pipes
import hydrapos.physics.series as series
import hydrapos.physics.steady as steady
from hydrapos.cli import main

ROOT = Path(__file__).resolve().parents[1]
PHYSICS = [orifice, series, pipes, steady, operating_point]


def _public_functions(module):
    return [f for name, f in inspect.getmembers(module, inspect.isfunction)
            if not name.startswith("_") and f.__module__ == module.__name__]


@pytest.mark.parametrize("module", PHYSICS, ids=lambda m: m.__name__)
def test_physics_functions_are_documented(module):
    for f in _public_functions(module):
        doc = inspect.getdoc(f)
        assert doc, f"{f.__name__} has no docstring"
        if "Parameters\n" in doc:
            for name in inspect.signature(f).parameters:
                assert re.search(rf"\b{name.lstrip('*')}\b", doc.split("Parameters\n", 1)[1]), f"{f.__name__}: {name} undocumented"


@pytest.mark.parametrize("module", [orifice, series, steady], ids=lambda m: m.__name__)
def test_equation_functions_cite_the_paper(module):
    for f in _public_functions(module):
        assert re.search(r"Eqs?\. \(\d+", inspect.getdoc(f)), f"{f.__name__} cites no equation"


def test_readme_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    first_block = text.split("```sh", 1)[1].split("```", 1)[0]
    assert "make demo" in first_block and "make test" in first_block
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_readme_commands_run(capsys, tmp_path, monkeypatch):
    """Every `hydrapos ...` line of the README's command block runs and exits 0."""
    import shutil

    monkeypatch.chdir(tmp_path)
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    main(["params", "show", "paper-dn20"])
    (tmp_path / "my-circuit.toml").write_text(capsys.readouterr().out)
    text = (ROOT / "README.md").read_text()
    block = text.split("## Command line", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    lines = [line.split("#", 1)[0].strip() for line in block.splitlines() if line.startswith("hydrapos ")]
    assert len(lines) >= 6
    for line in lines:
        assert main(shlex.split(line)[1:]) == 0, line
        capsys.readouterr()
