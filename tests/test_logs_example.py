"""docs/logs-to-bench.md, "From your logs to your test bench", run literally: its files
are written into a fresh folder and its commands run there in order — `gemsmpc ...`
through the in-process `gemsmpc.cli.main` with the command's own argv, `python X.py` with
this interpreter, `cc` and the compiled program as they are. Then the outcomes are checked:
the imported data records its source, the models and the policy are the example's system's,
the loop's decisions, the C program's output."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import gemsmpc
import pytest
from gemsmpc.cli import main
from gemsmpc.models import load_models
from gemsmpc.plant.dataset import load_dataset
from gemsmpc.system import load_system

# an end-to-end job of the command line (see test_readme_system)
pytestmark = pytest.mark.pipeline

DOC = Path(__file__).resolve().parent.parent / "docs" / "logs-to-bench.md"
_FILE = re.compile(r"<!-- file: (\S+) -->\n```[a-z]*\n(.*?)^```", re.S | re.M)
_RUN = re.compile(r"<!-- run -->\n```bash\n(.*?)^```", re.S | re.M)


def doc_commands(text: str) -> list[list[str]]:
    """The argv of every line of the blocks marked `<!-- run -->`, in order."""
    return [shlex.split(line) for block in _RUN.findall(text)
            for line in block.splitlines() if line.strip()]


def run_line(argv: list[str], cwd: Path) -> str:
    """One command of the page, run in `cwd`; its stdout (stderr for gemsmpc's warnings)."""
    if argv[0] == "gemsmpc":
        out, err = io.StringIO(), io.StringIO()
        old = os.getcwd()
        os.chdir(cwd)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(argv[1:])
        finally:
            os.chdir(old)
        assert code == 0, (argv, err.getvalue()[-2000:])
        return out.getvalue() + err.getvalue()
    if argv[0] == "python":
        argv = [sys.executable, *argv[1:]]
    # the example's scripts import the gemsmpc this test imports (installed, or a source tree)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(Path(gemsmpc.__file__).resolve().parent.parent),
         *filter(None, [os.environ.get("PYTHONPATH")])])}
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (argv, done.stdout[-2000:], done.stderr[-2000:])
    return done.stdout


def test_the_logs_to_bench_example_runs_as_written(tmp_path: Path) -> None:
    text = DOC.read_text()
    files = dict(_FILE.findall(text))
    assert set(files) == {"heater.toml", "heater.py", "make_logs.py", "bench_loop.py",
                          "run_policy.c"}
    for name, body in files.items():
        (tmp_path / name).write_text(body)
    commands = doc_commands(text)
    assert [c[0] for c in commands] == ["python", "gemsmpc", "gemsmpc", "gemsmpc", "gemsmpc",
                                        "python", "cc", "./run_policy"]
    outputs = [run_line(c, tmp_path) for c in commands]
    system = load_system(tmp_path / "heater.toml")
    # the import: the records of consecutive rows, the missing cycle breaking one pair
    ds = load_dataset(tmp_path / "heater" / "data", system=system)
    meta = json.loads((tmp_path / "heater" / "data" / "metadata.json").read_text())
    log = (tmp_path / "logs.csv").read_bytes()
    assert meta["imported"]["file_sha256"] == hashlib.sha256(log).hexdigest()
    assert meta["imported"]["columns"] == {"h": "level_m", "T": "temp_K", "F": "inflow_m3min",
                                           "Q": "heater_kW"}
    assert len(ds.x) == 3000 - 1 - 2  # 2,999 rows, the gap breaks one of their 2,998 pairs
    assert (tmp_path / "heater" / "data" / "coverage.json").is_file()
    # the models and the policy are the example's system's
    assert load_models(tmp_path / "heater" / "models").system == system
    assert (tmp_path / "heater" / "policy.c").is_file()
    assert "#define GEMSMPC_POLICY_NX 2" in (tmp_path / "heater" / "policy.h").read_text()
    # the loop: 40 decisions (their times are measured by benches/deadline_loop.py, not
    # asserted here: a timing is a benchmark's), and where it ended
    loop = outputs[5]
    m = re.search(r"40 decisions, slowest ([0-9.]+) ms, fallbacks (\d+)", loop)
    assert m is not None, loop
    assert 0 <= int(m.group(2)) <= 40
    assert re.search(r"final state h = [0-9.]+ m, T = [0-9.]+ K", loop)
    # the C program printed the policy's input inside the input box
    c = re.fullmatch(r"F = ([0-9.]+) m3/min, Q = ([0-9.]+) kW, guard (inside|handed over)\n",
                     outputs[7])
    assert c is not None, outputs[7]
    assert 0.2 <= float(c.group(1)) <= 0.8 and 0.0 <= float(c.group(2)) <= 25.0
