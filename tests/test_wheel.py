"""The wheel carries its configs and checkpoints: built, installed in a fresh venv (not
editable), and run from another directory."""

import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_wheel_runs_the_smoke_experiment_from_another_directory(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path / "dist"), str(ROOT)], check=True, capture_output=True)
    wheel = next((tmp_path / "dist").glob("phase_rl-*.whl"))
    # the venv sees this interpreter's packages (torch, torchrl, hydra: nothing is downloaded);
    # phase_rl itself comes from the wheel, installed into the venv's own site-packages
    venv.EnvBuilder(system_site_packages=True, with_pip=False).create(tmp_path / "venv")
    python = str(tmp_path / "venv" / "bin" / "python")
    subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([python, "-c", "import phase_rl.config as c; print(c.CONF_DIR)"], cwd=elsewhere,
                           check=True, capture_output=True, text=True).stdout.strip()
    assert where.startswith(str(tmp_path / "venv")) and (Path(where) / "experiment" / "ci_smoke.yaml").is_file()
    shipped = Path(where).parent / "checkpoints"
    assert (shipped / "estimator.pt").is_file() and (shipped / "agents" / "group1_ring_seed11.pt").is_file()  # the report's agents
    result = subprocess.run([python, "-m", "phase_rl.train", "+experiment=ci_smoke", "progress=false",
                             f"hydra.run.dir={elsewhere / 'run'}"], cwd=elsewhere, capture_output=True, text=True,
                            timeout=1200)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (elsewhere / "run" / "results.json").is_file() and (elsewhere / "run" / "config.yaml").is_file()
