"""retain_freed_memory keeps a freed big buffer mapped, where glibc's defaults hand it back.

Each case runs in a fresh interpreter: the setting is process-wide and cannot be undone.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's"
)

MIB = 1 << 20
SCRIPT = """
import json, os, sys
import numpy as np
from rise_serve.model.allocator import retain_freed_memory

applied = retain_freed_memory() if sys.argv[1] == "retain" else None
page = os.sysconf("SC_PAGE_SIZE")

def resident():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page

buffer = np.ones(64 << 20, dtype=np.uint8)  # 64 MiB, every page touched
held = resident()
del buffer
released = held - resident()
again = np.ones(64 << 20, dtype=np.uint8)  # the next request's buffer of the same size
print(json.dumps({"applied": applied, "released": released, "grew": resident() - (held - released)}))
"""


def run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_a_freed_buffer_stays_mapped_for_the_next_request():
    default, retained = run("default"), run("retain")
    # glibc's defaults unmap a 64 MiB block on free (what made every batch fault its pages in again)
    assert default["released"] > 48 * MIB
    assert retained["applied"] is True
    assert retained["released"] < 4 * MIB
    # the next buffer of that size reuses the kept pages instead of mapping new ones
    assert retained["grew"] < 4 * MIB


def test_calling_it_twice_is_harmless():
    # in a child: the test process keeps glibc's settings for everything else
    out = subprocess.run(
        [sys.executable, "-c", "from rise_serve.model.allocator import retain_freed_memory as r; print(r(), r())"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.split() == ["True", "True"]
