"""Shared test set-up: a persistent JAX compilation cache under the project, compiled fixtures, and
multi-device checks that run in the background.

A test module may declare ``BACKGROUND_RUNS = {test name: (python script, host device count)}``: each
selected test's script starts in its own process when collection ends, so its compiles use the second
CPU core while the main process runs the tests before it; the test takes the outcome through the
``background_run`` fixture. The script gets one argument, a fresh output path.
"""

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

_BACKGROUND: dict = {}  # test name -> (process, its directory)


def _start_background(name: str, script: str, devices: int) -> None:
    root = Path(tempfile.mkdtemp(prefix="pushjax-background-"))
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    with open(root / "stderr.txt", "w") as err:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [sys.executable, "-c", script, str(root / "out")], env=env, stdout=subprocess.DEVNULL, stderr=err
        )
    _BACKGROUND[name] = (proc, root)


def pytest_collection_finish(session):
    for item in session.items:  # after -k / -m deselection
        runs = getattr(getattr(item, "module", None), "BACKGROUND_RUNS", {})
        name = getattr(item, "originalname", item.name)
        if name in runs and name not in _BACKGROUND:
            _start_background(name, *runs[name])


@pytest.fixture
def background_run(request):
    """``wait(timeout_s) -> (returncode, stderr tail, output path)`` of this test's background script."""
    name = request.node.originalname

    def wait(timeout_s: float = 900.0):
        if name not in _BACKGROUND:  # not started at collection (e.g. the module was not collected)
            _start_background(name, *request.module.BACKGROUND_RUNS[name])
        proc, root = _BACKGROUND[name]
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        return proc.returncode, (root / "stderr.txt").read_text()[-3000:], root / "out"

    return wait


def pytest_sessionfinish(session, exitstatus):
    for proc, root in _BACKGROUND.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(root, ignore_errors=True)
