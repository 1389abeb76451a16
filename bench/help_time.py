"""How long `--help` takes for each command line, this tree against a baseline commit, interleaved.

    python bench/help_time.py --baseline 7479b51 --runs 5

The baseline is exported with `git archive` into a temporary folder and imported from there (a
`rise_serve/` folder of links to its top-level folders, first on PYTHONPATH), so both run on the
same interpreter and packages; runs alternate, so a busy machine slows both alike.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import baseline_tree, cpu_line

CLIS = {
    "rise-serve": "rise_serve.server.cli",
    "rise-export": "rise_serve.export.cli",
    "rise-infer": "rise_serve.export.infer_cli",
    "rise-load": "rise_serve.client.loadtest.cli",
    "rise-router": "rise_serve.server.router",
}


def help_seconds(module: str, pythonpath: Path | None) -> float:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", module, "--help"], env=env, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", default="main", help="git ref to compare with (default %(default)s)")
    p.add_argument("--runs", type=int, default=5, help="runs per command and tree (default %(default)s)")
    args = p.parse_args()
    print(cpu_line())
    with tempfile.TemporaryDirectory() as tmp:
        base = baseline_tree(args.baseline, Path(tmp))
        print(f"| command | {args.baseline} median s | this tree median s | ratio |")
        print("|---|---|---|---|")
        for name, module in CLIS.items():
            before, after = [], []
            for _ in range(args.runs):
                before.append(help_seconds(module, base))
                after.append(help_seconds(module, None))
            b, a = statistics.median(before), statistics.median(after)
            print(f"| `{name} --help` | {b:.2f} | {a:.2f} | {b / a:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
