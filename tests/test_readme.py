"""The README stays true: its set-up commands are what CI runs, its tour code runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _blocks(lang: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def test_ci_runs_exactly_the_readme_setup_commands():
    commands = [line for block in _blocks("bash") for line in block.strip().splitlines()]
    assert len(commands) == 2, "the README's set-up is two commands"
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    for command in commands:
        assert command in ci, f".ci/run does not run the README command: {command}"


def test_readme_tour_code_runs(capsys):
    (code,) = _blocks("python")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    printed = capsys.readouterr().out
    assert "reach → target → robot → velocity" in printed
    assert namespace["action"].shape == (2,)
    assert bool(namespace["action"].abs().sum() > 0)
