"""The command line as a whole: fast help, lazy heavy imports, version."""

import subprocess
import sys

from _helpers import run_cli
from slicecli.cli import COMMANDS


def test_help_lists_every_command_without_heavy_imports():
    code = ("import sys; from slicecli.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('numpy', 'pandas', 'torch', 'faiss', 'cv2', 'numba', 'matplotlib') if m in sys.modules]\n"
            "print('HEAVY', heavy)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "HEAVY []" in res.stdout
    for name in COMMANDS:
        assert name in res.stdout
    assert "unavailable" not in res.stdout


def test_every_command_has_help(capsys):
    for name in COMMANDS:
        code, out, err = run_cli(capsys, name, "--help")
        assert code == 0, (name, err)
        assert "Usage:" in out


def test_unknown_command_and_version(capsys):
    code, _, err = run_cli(capsys, "frobnicate")
    assert code == 2 and "No such command" in err
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and "0.1.0" in out
