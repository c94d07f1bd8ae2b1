"""The README's worked example runs and prints a sensible posterior."""

import re
from pathlib import Path


def test_readme_example_runs(capsys):
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    lowest_attached, highest_free = (float(v) for v in capsys.readouterr().out.split("\n")[0].split())
    assert lowest_attached > 0.5 > highest_free


def test_cli_help_lists_every_command():
    from bro_console.cli import command_modules, build_parser

    text = build_parser().format_help()
    for name in command_modules():
        assert name.replace("_", "-") in text


def test_every_command_has_help(capsys):
    import pytest

    from bro_console.cli import command_modules, main

    for name in command_modules():
        with pytest.raises(SystemExit) as exit_info:
            main([name.replace("_", "-"), "--help"])
        assert exit_info.value.code == 0
        assert "usage: bro-console" in capsys.readouterr().out
