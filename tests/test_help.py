"""`--help` of every entry script: it exits 0 and lists every flag the script accepts.

A help text is the first documentation a user reads, and argparse only formats it when asked: a stray "%"
in one flag's help (argparse's own format character) crashes `--help` and nothing else. Each script's
parser is captured in-process (its parse_args intercepted before it parses anything), and its flags are
compared with what `python -m SCRIPT --help` prints in a process of its own.
"""

import argparse
import importlib
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["train", "evaluate", "tools.bench", "tools.sweep", "tools.collisions", "tools.information"]
if os.path.exists(os.path.join(ROOT, "tools", "thin_progress.py")):
    SCRIPTS.append("tools.thin_progress")


class _Captured(Exception):
    def __init__(self, parser):
        self.parser = parser


def script_parser(name: str, monkeypatch) -> argparse.ArgumentParser:
    """The ArgumentParser that `name`'s main() builds, captured at its first parse."""
    def capture(self, *args, **kwargs):
        raise _Captured(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", capture)
    monkeypatch.setattr(sys, "argv", [name, "--help"])
    module = importlib.import_module(name)
    try:
        try:
            module.main(["--help"])
        except TypeError:  # a main() that reads sys.argv itself
            module.main()
    except _Captured as captured:
        return captured.parser
    raise AssertionError(f"{name}.main() returned without parsing its arguments")


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_exits_0_and_lists_every_flag(name, monkeypatch):
    parser = script_parser(name, monkeypatch)
    flags = [s for action in parser._actions if action.help != argparse.SUPPRESS
             for s in action.option_strings if s.startswith("--")]
    assert "--help" in flags and len(flags) > 1
    done = subprocess.run([sys.executable, "-m", name, "--help"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "MPLBACKEND": "Agg"})
    assert done.returncode == 0, done.stderr[-2000:]
    missing = [f for f in flags if f not in done.stdout]
    assert not missing, f"{name} --help does not list {missing}"
