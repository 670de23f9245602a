"""``python -m slicecli``: the command line as a module (how torchrun starts it)."""
import subprocess
import sys
from pathlib import Path

import slicecli

TREE = Path(slicecli.__file__).resolve().parents[1]


def test_python_dash_m_slicecli_runs_the_cli():
    p = subprocess.run([sys.executable, "-m", "slicecli", "train", "--help"], capture_output=True, text=True,
                       timeout=120, env={"PYTHONPATH": str(TREE), "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stderr
    assert "slice" in p.stdout and "retrieval" in p.stdout
    bad = subprocess.run([sys.executable, "-m", "slicecli", "no-such-command"], capture_output=True, text=True,
                         timeout=120, env={"PYTHONPATH": str(TREE), "PATH": "/usr/bin:/bin"})
    assert bad.returncode == 2 and "No such command" in bad.stderr
