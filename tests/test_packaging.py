"""The built wheel alone: installed in a fresh environment, it carries its scenarios and templates and runs."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX venv layout")
def test_wheel_in_a_fresh_venv_runs_compare(tmp_path):
    """`pip wheel .`, a new venv without the source tree, `mompc compare --steps 5` there.

    The new venv reaches the third-party dependencies through a .pth file naming this
    environment's site-packages (so nothing is downloaded); the project itself comes from
    the wheel only, and the command runs outside the checkout.
    """
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(wheels)],
                   check=True, capture_output=True, timeout=600)
    wheel = next(wheels.glob("mompc_bench-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, capture_output=True, timeout=600)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run([python, "-c", "import problems, reports; print(problems.__file__, reports.__file__)"],
                           check=True, capture_output=True, text=True, cwd=tmp_path, env=env).stdout
    assert str(ROOT) not in where and site in where
    out = tmp_path / "cmp"
    proc = subprocess.run([venv / "bin" / "mompc", "compare", "--steps", "5", "--solvers", "ipopt", "--no-scaling",
                           "--out", str(out)], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "index.html").stat().st_size > 10_000
    assert (out / "results" / "runs" / "paper-lo" / "ipopt" / "trajectory.csv").is_file()
    solve = subprocess.run([venv / "bin" / "mompc", "solve", "paper-ws", "--json"], capture_output=True, text=True,
                           cwd=tmp_path, env=env, timeout=300)
    assert solve.returncode == 0 and '"success": true' in solve.stdout
