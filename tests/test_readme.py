"""Every command of the README's "Your own recording" section runs as written (from the
repository root, on the sample recordings), the training one on short settings."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Your own recording"
#: Appended to the train commands to keep them short (one buffer length, one baseline, no bars).
SHORT_TRAIN = ["trainer.evaluation.buffer_samples=[200]", "trainer.evaluation.baselines=[phase_portrait]", "progress=false"]


def section_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    blocks = re.findall(r"```bash\n(.*?)```", text[start : end if end >= 0 else None], re.DOTALL)
    assert len(blocks) == 1, "the section has one fenced block of commands"
    return [line.strip() for line in blocks[0].splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_the_section_has_the_commands_the_issue_asks_for():
    commands = section_commands()
    assert any(c.startswith("python -m phase_rl.estimate input=") and "marker=" in c for c in commands)
    assert any("+experiment=estimator_eval" in c and "data.source=" in c and "data.marker=" in c for c in commands)


def estimate_tables(output):
    """The CSV ``estimate`` wrote, or each of those in the folder it wrote (``output=DIR/``)."""
    paths = sorted(output.glob("*.csv")) if output.is_dir() else [output]
    assert paths, f"{output}: nothing written"
    return [np.genfromtxt(path, delimiter=",", names=True) for path in paths]


@pytest.mark.slow
@pytest.mark.parametrize("command", section_commands())
def test_readme_command_runs(tmp_path, command):
    argv = shlex.split(command)
    assert argv[:2] == ["python", "-m"]
    # the commands name the samples relative to the repository root; the outputs go to tmp_path
    argv = [re.sub(r"=tests/", f"={ROOT}/tests/", a) for a in argv[2:]]
    outputs = [tmp_path / a.split("=", 1)[1] for a in argv if a.startswith("output=")]
    argv = [f"output={tmp_path / a.split('=', 1)[1]}" if a.startswith("output=") else a for a in argv]
    if argv[0] == "phase_rl.train":
        argv += [*SHORT_TRAIN, f"hydra.run.dir={tmp_path / 'run'}"]
    result = subprocess.run([sys.executable, "-m", *argv], check=False, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    for output in outputs:
        for table in estimate_tables(output):
            phases = [name for name in table.dtype.names if name.startswith("phase")]
            valid = [name for name in table.dtype.names if name.startswith("valid")]
            assert table.dtype.names[0] == "t" and len(phases) == len(valid) >= 1
            # one marker (t,phase,valid) or markers=all (t,phase_<m>,valid_<m>, ...); some markers may stay still
            assert any(np.isfinite(table[name][-100:]).all() for name in phases)
    if argv[0] == "phase_rl.train":
        assert (tmp_path / "run" / "results.json").is_file() and "phase_portrait" in result.stdout
    if "--help" in argv:
        assert "examples:" in result.stdout
