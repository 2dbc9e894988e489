"""Behaviour across processes: Ctrl-C stops long Rust work within a second; the README's
Python example runs as written; the type stubs check."""

import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from conftest import REPO

# The child restores Python's SIGINT handler: a suite started in the background by a shell
# without job control (`cmd &`) inherits SIGINT ignored, and Python then keeps it ignored.
CHILD = textwrap.dedent("""
    import signal, sys, time, vservo
    signal.signal(signal.SIGINT, signal.default_int_handler)
    print("started", flush=True)
    try:
        vservo.generate_dynamics_data(trajectories=2000, steps=100, parallel=4, progress=False)
        print("finished", flush=True)
    except KeyboardInterrupt:
        print("interrupted", time.monotonic(), flush=True)
        sys.exit(0)
""")


@pytest.mark.parametrize("work", ["data", "training"])
def test_ctrl_c_interrupts_long_rust_work_within_a_second(work):
    code = CHILD
    if work == "training":
        code = CHILD.replace(
            "vservo.generate_dynamics_data(trajectories=2000, steps=100, parallel=4, progress=False)",
            "d = vservo.generate_dynamics_data(trajectories=4, steps=5, parallel=4, progress=False);"
            " print('training', flush=True);"
            " vservo.train_dynamics(d, iterations=10**7, progress=False)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "started"
    if work == "training":
        assert p.stdout.readline().strip() == "training"
    time.sleep(2.0)
    sent = time.monotonic()
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    m = re.search(r"interrupted ([0-9.]+)", out)
    assert m, (out, err)
    assert float(m.group(1)) - sent < 1.0, f"took {float(m.group(1)) - sent:.2f} s"


def _readme_python_example():
    text = (REPO / "README.md").read_text()
    m = re.search(r"<!-- python-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README has no python example block marked <!-- python-example -->"
    return m.group(1)


@pytest.mark.slow
def test_readme_python_example_runs_as_written(tmp_path):
    code = _readme_python_example()
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "±" in r.stdout


@pytest.mark.slow
def test_type_stubs_check_with_mypy():
    r = subprocess.run([sys.executable, "-m", "mypy", "--no-incremental",
                        str(REPO / "python" / "vservo")],
                       capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
