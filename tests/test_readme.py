"""The README's quick start, run line by line as a new user would: every `afmjax` command exits
0 and writes the files it names (plots, folders, redirected output)."""

import json
import os
import re
import shlex
import shutil
import subprocess

import pytest

README = os.path.join(os.path.dirname(__file__), "..", "README.md")


def quick_start_commands():
    text = open(README).read()
    block = text.split("## Quick start", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    lines = [line.split("  #", 1)[0].strip() for line in block.splitlines()]
    return [line for line in lines if line.startswith("afmjax")]


def test_quick_start_lists_every_command():
    names = {shlex.split(c)[1] for c in quick_start_commands()}
    assert {"simulate", "image", "thermal", "tune", "sweep", "reproduce", "presets", "--version"} <= names


def _written(command):
    """Files and folders the command line says it writes: --plot/--out/--npz targets, > FILE."""
    words = shlex.split(command)
    out = [words[i + 1] for i, w in enumerate(words[:-1]) if w in ("--plot", "--out", "--npz")]
    return out + re.findall(r">\s*(\S+)", command)


@pytest.mark.parametrize("command", quick_start_commands())
def test_quick_start_command_runs(command, tmp_path):
    exe = shutil.which("afmjax")
    assert exe, "the afmjax console script is installed (pip install -e .)"
    res = subprocess.run(
        command,
        shell=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        env=os.environ | {"MPLBACKEND": "Agg"},
    )
    assert res.returncode == 0, f"{command}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr
    for path in _written(command):
        full = tmp_path / path
        assert full.exists(), f"{command} did not write {path}"
        assert full.is_dir() and any(full.iterdir()) or full.stat().st_size > 0
        if path.endswith(".json"):
            assert "provenance" in json.loads(full.read_text())  # one parseable object on stdout
