"""The tagvio command: version, help, unknown commands, not-yet-built commands."""

from __future__ import annotations

import subprocess
import sys

import pytest

from apps import cli
from tagvio import __version__


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", *args], capture_output=True, text=True, check=False
    )


def test_version_and_help() -> None:
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"tagvio {__version__}"
    r = run("--help")
    assert r.returncode == 0 and all(name in r.stdout for name in cli.COMMANDS)


def test_unknown_command_and_service() -> None:
    r = run("fly")
    assert r.returncode == 2 and "unknown command 'fly'" in r.stderr
    r = run("run", "teleporter")
    assert r.returncode == 2 and "unknown service 'teleporter'" in r.stderr


def test_a_command_not_built_yet_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(cli.COMMANDS, "future", ("tagvio.not_a_module_yet", "later"))
    assert cli.main(["future"]) == 2
    assert "not built yet" in capsys.readouterr().err


def test_errors_are_one_line_exit_1(tmp_path) -> None:
    r = run("map", "info", str(tmp_path / "nope.yaml"))
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "cannot read map file" in r.stderr
