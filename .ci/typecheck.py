"""mypy over the whole rise_serve package, with every module named as it is installed.

The top-level folders install as `rise_serve.<name>` (pyproject.toml's package-dir), a mapping
only the editable finder knows: from the folder names alone mypy would call model/config.py
`model.config` and could not follow `from ..protocol.options import ...`. So each file is
handed to mypy with its installed module name, read from the same package-dir table; errors
point at the real files.

    .venv/bin/python .ci/typecheck.py          # exit 1 and the errors when any are found
"""

from __future__ import annotations

import sys
from pathlib import Path

from mypy.build import build
from mypy.errors import CompileError
from mypy.main import process_options
from mypy.modulefinder import BuildSource

try:
    import tomllib
except ImportError:  # Python 3.10: mypy brings tomli
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]


def installed_modules() -> list[BuildSource]:
    """One source per .py file of every top-level package in package-dir, named rise_serve.*."""
    package_dir = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    sources = []
    for package, folder in package_dir.items():
        if package.count(".") != 1:  # subpackages lie inside their parent's folder
            continue
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = path.relative_to(REPO / folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            sources.append(BuildSource(str(path.relative_to(REPO)), ".".join((package, *parts))))
    return sources


def main() -> int:
    # options (and plugins, cache, strictness) come from [tool.mypy] in pyproject.toml
    _, options = process_options(["--config-file", str(REPO / "pyproject.toml"), "-c", "pass"])
    sources = installed_modules()
    try:
        result = build(sources, options)
    except CompileError as exc:  # a syntax error or an unreadable file
        print("\n".join(exc.messages), file=sys.stderr)
        return 2
    for line in result.errors:
        print(line)
    files = len(sources)
    if result.errors:
        print(f"mypy: {len([e for e in result.errors if ': error:' in e])} errors in {files} files", file=sys.stderr)
        return 1
    print(f"mypy: no issues in {files} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
