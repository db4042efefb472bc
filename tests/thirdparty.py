"""Third-party tools the interop tests run, installed from their registries at test time.

Nothing is copied into the repository: npm packages go to a cache directory
(``$STMPC_TEST_CACHE``, default ``~/.cache/stmpc-test``), reused by later runs; MAVProxy goes
there too, installed by pip with ``--no-deps`` and run on this venv's pymavlink (the stock one,
with its common dialect). A tool that cannot be installed makes its test skip with the reason.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CACHE = Path(os.environ.get("STMPC_TEST_CACHE", Path.home() / ".cache" / "stmpc-test"))

# versions the notes measured (/tmp/research/foxglove.md); pinned so a cache stays valid
NPM_PACKAGES = {
    "@mcap/core": "2.2.2",
    "@mcap/nodejs": "1.0.2",
    "@mcap/support": "1.1.0",
    "@foxglove/ws-protocol": "0.8.0",
    "ws": "8.23.2",
    "protobufjs": "8.8.1",
}
MAVPROXY = ["mavproxy==1.8.75", "pyserial", "defusedxml", "pynmeagps"]
JS = Path(__file__).resolve().parent / "js"


@contextlib.contextmanager
def _installing(name: str):
    """One installer at a time per tool: the suite's workers share the cache."""
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def node_modules() -> Path:
    """A directory with the pinned npm packages installed (skips the test if it cannot be)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm not installed: cannot run the @mcap/core and ws-protocol clients")
    with _installing("npm"):
        return _npm_install(npm)


def _npm_install(npm: str) -> Path:
    root = CACHE / "npm"
    stamp = root / "installed.json"
    if stamp.exists() and json.loads(stamp.read_text()) == NPM_PACKAGES:
        return root / "node_modules"
    root.mkdir(parents=True, exist_ok=True)
    (root / "package.json").write_text(json.dumps(
        {"name": "stmpc-test-tools", "private": True, "dependencies": NPM_PACKAGES}))
    try:
        out = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error"],
                             cwd=root, check=False, capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install timed out (240 s)")
    if out.returncode != 0:
        pytest.skip(f"npm install failed: {out.stderr.strip()[-300:]}")
    stamp.write_text(json.dumps(NPM_PACKAGES))
    return root / "node_modules"


def run_node(script: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run tests/js/SCRIPT with node, the cached packages on NODE_PATH."""
    modules = node_modules()
    # ESM does not read NODE_PATH: the scripts import through createRequire(NODE_MODULES)
    env = {**os.environ, "NODE_PATH": str(modules), "NODE_MODULES": str(modules)}
    return subprocess.run([shutil.which("node") or "node", str(JS / script), *args],
                          check=False, capture_output=True, text=True, timeout=timeout, env=env)


def mavproxy() -> list[str]:
    """The command that starts MAVProxy (headless: --no-deps beside this venv's pymavlink)."""
    target = CACHE / "mavproxy"
    script = target / "bin" / "mavproxy.py"
    with _installing("mavproxy"):
        _pip_install_mavproxy(target, script)
    return [sys.executable, str(script)]


def _pip_install_mavproxy(target: Path, script: Path) -> None:
    if not script.exists():
        try:
            out = subprocess.run(
                [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                 "--target", str(target), *MAVPROXY],
                check=False, capture_output=True, text=True, timeout=240)
        except subprocess.TimeoutExpired:
            pytest.skip("pip install mavproxy timed out (240 s)")
        if out.returncode != 0 or not script.exists():
            pytest.skip(f"pip install mavproxy failed: {out.stderr.strip()[-300:]}")


def mavproxy_env() -> dict[str, str]:
    target = str(CACHE / "mavproxy")
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": target + (os.pathsep + path if path else ""),
            "PYTHONUNBUFFERED": "1"}
