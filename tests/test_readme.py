"""The README's "Using it" commands work as typed after its set-up: each is a command with
options this version has, and the README says how `semantify` gets onto the PATH."""

from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path

import click
import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def using_it_commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Using it", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.split("  #")[0].strip() for line in block.splitlines() if line.startswith("semantify ")]


def test_the_readme_says_how_to_reach_the_command_and_the_venv_has_it():
    section = README.read_text(encoding="utf-8").split("## Using it", 1)[1].split("\n## ", 1)[0]
    assert "source .venv/bin/activate" in section and ".venv/bin/semantify" in section
    if sys.prefix != sys.base_prefix:  # run from a virtual environment, as the set-up makes
        assert (Path(sys.executable).parent / "semantify").is_file(), "the set-up installs the console script"


@pytest.mark.parametrize("line", using_it_commands())
def test_each_using_it_command_parses_with_this_versions_options(line):
    import typer.main

    from semantify.cli import _add_commands, app

    if not app.registered_groups:
        _add_commands()
    args = shlex.split(line)[1:]
    command: click.Command = typer.main.get_command(app)
    path = ["semantify"]
    while isinstance(command, click.Group):
        name = args.pop(0)
        command = command.get_command(click.Context(command), name)
        assert command is not None, f"{line!r}: no command {name!r}"
        path.append(name)
    command.make_context(" ".join(path), args)  # an unknown option or a missing argument raises here


def test_the_distribution_name_is_one_the_readme_installs_and_the_plugins_depend_on():
    """The PyPI name ``semantify`` is another project's: ours is ``DISTRIBUTION`` everywhere (the
    project, each plugin's dependency, the README's install line), and the command stays ``semantify``."""
    import tomllib

    from semantify.version import DISTRIBUTION

    root = README.parent
    project = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert DISTRIBUTION != "semantify" and project["name"] == DISTRIBUTION
    assert project["scripts"] == {"semantify": "semantify.cli:run"}
    assert all(extra.startswith(f"{DISTRIBUTION}[") for extra in project["optional-dependencies"]["all"])
    plugins = sorted([*root.glob("plugins/*/pyproject.toml"), *root.glob("examples/*/pyproject.toml")])
    assert len(plugins) >= 5
    for path in plugins:
        needs = tomllib.loads(path.read_text(encoding="utf-8"))["project"]["dependencies"]
        assert DISTRIBUTION in needs and "semantify" not in needs, path
    assert f"pip install '{DISTRIBUTION}[all]'" in README.read_text(encoding="utf-8").split("## Using it", 1)[0]
