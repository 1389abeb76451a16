"""The layering in pyproject.toml's [tool.importlinter] holds: the kernel under both sides, imports one way."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("protocol", "client", "model", "export", "server")


def test_import_contracts_hold():
    lint = Path(sys.executable).with_name("lint-imports")
    command = [str(lint)] if lint.exists() else [shutil.which("lint-imports") or "lint-imports"]
    result = subprocess.run([*command, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    # grimp found every module: a contract over modules it never saw would pass vacuously
    # (rise_serve is a namespace that only the editable finder maps onto the folders)
    analysed = int(re.search(r"Analyzed (\d+) files", result.stdout).group(1))
    ours = [p for folder in FOLDERS for p in (REPO / folder).rglob("*.py")]
    assert analysed >= len(ours), result.stdout
