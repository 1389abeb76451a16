"""What the README and docs/ tell a new user matches the code: commands, flags, names, messages."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def code_blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", text, flags=re.M | re.S)


def logical_lines(script: str) -> list[str]:
    """Shell lines with backslash continuations joined and whitespace normalised."""
    joined = re.sub(r"\\\n\s*", " ", script)
    return [" ".join(line.split()) for line in joined.splitlines() if line.strip() and not line.startswith("#")]


def section(text: str, title: str) -> str:
    start = text.index(title)
    following = re.search(r"^#{1,3} ", text[start + len(title) :], flags=re.M)
    return text[start : start + len(title) + (following.start() if following else len(text))]


def test_ci_runs_exactly_the_readme_set_up_commands():
    setup = code_blocks(section(README, "## Set-up"), "bash")[0]
    commands = logical_lines(setup)
    assert len(commands) == 2, commands  # the install and the test command
    ci = logical_lines((REPO / ".ci" / "run").read_text())
    for command in commands:
        assert command in ci, f".ci/run does not run the README's {command!r}"


def test_the_cpu_build_of_torch_is_what_the_set_up_asks_for():
    install = logical_lines(code_blocks(section(README, "## Set-up"), "bash")[0])[0]
    torch_step = re.search(r"pip install ([^&]*) torch ([^&]*)&&", install)
    assert torch_step, install
    options = torch_step.group(1) + " " + torch_step.group(2)
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in options
    assert "--no-deps" in options and "-c constraints.txt" in options
    # the package install after it does not ask for another torch index
    rest = install[install.index(torch_step.group(0)) + len(torch_step.group(0)) :]
    assert "download.pytorch.org" not in rest and '-e ".[server,dev]"' in rest


def test_the_layout_table_lists_every_docs_page():
    layout = section(README, "## Layout")
    docs_row = next(line for line in layout.splitlines() if line.startswith("| `docs/`"))
    for page in sorted((REPO / "docs").glob("*.md")):
        assert f"`{page.name}`" in docs_row, f"README's layout table does not list docs/{page.name}"
    assert "`CHANGELOG.md`" in layout


def test_the_robot_example_defines_everything_it_uses():
    example = next(block for block in code_blocks(README, "python") if "RiseClient" in block)
    result = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--select", "F", "--stdin-filename", "readme_example.py", "-"],
        input=example,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, f"the README's robot example:\n{result.stdout}"
    import rise_serve.client as client

    for names in re.findall(r"from rise_serve\.client import \(?([^)]*?)\)?\n\n", example, flags=re.S):
        for name in re.findall(r"\w+", names):
            assert hasattr(client, name), f"rise_serve.client has no {name}"
    assert "RealSenseCamera" in example and "camera.read()" in example


def help_flags(program: str) -> set[str]:
    modules = {
        "rise-serve": "rise_serve.server.cli",
        "rise-export": "rise_serve.export.cli",
        "rise-infer": "rise_serve.export.infer_cli",
        "rise-view": "rise_serve.export.view_cli",
        "rise-load": "rise_serve.client.loadtest.cli",
        "rise-record": "rise_serve.protocol.recordings.cli",
        "rise-router": "rise_serve.server.router",
    }
    import importlib

    parser = importlib.import_module(modules[program]).build_parser()
    return {flag for action in parser._actions for flag in action.option_strings}


DOCS = {"README.md": README, **{f"docs/{p.name}": p.read_text() for p in (REPO / "docs").glob("*.md")}}


PROGRAMS = ("rise-serve", "rise-export", "rise-infer", "rise-view", "rise-load", "rise-record", "rise-router")


def invocations(command: str) -> list[tuple[str, str]]:
    """(program, its arguments) for each rise-* program a shell line runs."""
    found = []
    for part in re.split(r"&&|\|\||[;|]", command):
        words = part.split()
        while words and re.match(r"^[A-Z_]+=", words[0]):  # VAR=value before the program
            words.pop(0)
        if words and words[0].rsplit("/", 1)[-1] in PROGRAMS:
            found.append((words[0].rsplit("/", 1)[-1], " ".join(words[1:])))
    return found


@pytest.mark.parametrize("name", list(DOCS))
def test_every_flag_a_command_is_shown_with_exists(name):
    """`rise-serve --nheads` in a doc, but no such flag, is how a user loses an afternoon."""
    text = DOCS[name]
    commands = [line for block in code_blocks(text, "bash") for line in logical_lines(block)]
    commands += re.findall(r"`(rise-[a-z]+ [^`]+)`", text)
    checked = 0
    for command in commands:
        for program, args in invocations(command):
            known = help_flags(program)
            for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", args.split("#")[0]):
                assert flag in known, f"{name}: `{program} ... {flag}`, but {program} has no {flag}"
                checked += 1
    if name == "README.md":
        assert checked > 20, checked


def test_rise_record_examples_use_a_camera_mode():
    from rise_serve.protocol.recordings.realsense import RealSenseConfig

    fps_help = next(f for f in dataclasses.fields(RealSenseConfig) if f.name == "fps").metadata["help"]
    modes = {int(m) for m in re.search(r"\(([\d, ]+) on D4xx\)", fps_help).group(1).split(",")}
    fps = [int(f) for f in re.findall(r"rise-record [^\n]*--fps (\d+)", README)]
    assert fps and set(fps) <= modes, (fps, modes)


def test_the_api_page_names_every_config_field_mode_and_status_field():
    from rise_serve.client import ClientConfig, Command, SafetyConfig, available_modes
    from rise_serve.client.rise_client import LinkStatus
    from rise_serve.protocol.wire import ServerTimings

    page = (REPO / "docs" / "client-api.md").read_text()
    for cls in (ClientConfig, SafetyConfig, LinkStatus, Command, ServerTimings):
        for f in dataclasses.fields(cls):
            assert f"`{f.name}`" in page, f"docs/client-api.md does not describe {cls.__name__}.{f.name}"
    for mode in available_modes():
        assert f"`{mode}`" in page, f"docs/client-api.md does not describe the ensembling mode {mode!r}"


def test_the_changelog_states_the_versions_it_describes():
    from rise_serve.export.bundle import BUNDLE_FORMAT_VERSION
    from rise_serve.protocol.wire import PROTOCOL_VERSION

    changelog = (REPO / "CHANGELOG.md").read_text()
    assert "## Compatibility policy" in changelog
    assert f"Wire protocol version {PROTOCOL_VERSION}, bundle format version {BUNDLE_FORMAT_VERSION}." in changelog


def test_troubleshooting_quotes_the_messages_the_code_gives(tmp_path):
    import torch

    from rise_serve.export.publish import OutputInUse, check_destination
    from rise_serve.model.checkpoint import CheckpointError, read_state_dict
    from rise_serve.protocol.addresses import check_zenoh_endpoint, parse_host_port
    from rise_serve.server.service import InferenceService

    messages = []
    for check, args in (
        (parse_host_port, ("http://0.0.0.0:8000", "--http")),
        (check_zenoh_endpoint, ("0.0.0.0:7447", "--zenoh-listen")),
        (check_zenoh_endpoint, ("tcp/gpu-box", "--zenoh-connect")),
    ):
        with pytest.raises(ValueError) as err:
            check(*args)
        messages.append(str(err.value))
    ckpt = tmp_path / "policy_last.ckpt"
    torch.save({"w": torch.zeros(1000)}, ckpt)
    for content in (ckpt.read_bytes()[:2000], b"version https://git-lfs.github.com/spec/v1\n", b"<html>", b""):
        ckpt.write_bytes(content)
        with pytest.raises(CheckpointError) as err:
            read_state_dict(ckpt)
        messages.append(str(err.value).replace(f"{tmp_path}/", ""))
    torch.save({"epoch": 1, "state_dict": {"a": torch.zeros(1)}}, ckpt)
    with pytest.raises(CheckpointError) as err:
        read_state_dict(ckpt)
    messages.append(str(err.value).replace(f"{tmp_path}/", ""))
    folder = tmp_path / "policy.rise"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(OutputInUse) as err:
        check_destination(folder)
    messages.append(str(err.value).replace(f"{tmp_path}/", ""))
    messages.append(InferenceService.unauthorized_reason(None))
    page = (REPO / "docs" / "troubleshooting.md").read_text()
    for message in messages:
        assert message in page, f"docs/troubleshooting.md does not quote: {message}"


def test_the_readme_sim_sequence_is_the_demo_recipe():
    """The shipped demo model was trained by client/sim/recipe.py; the README's commands are that recipe."""
    from rise_serve.client.sim.recipe import DEMO_DEMONSTRATIONS, DEMO_TRAIN_ARGS

    block = logical_lines(code_blocks(section(README, "## Simulate, train, serve, measure"), "bash")[0])
    strip = [line.split("#")[0].strip() for line in block]
    assert f"rise-sim record --out sim-data --demos {DEMO_DEMONSTRATIONS}" in strip
    assert f"rise-train --data sim-data --ckpt-dir runs/demo {' '.join(DEMO_TRAIN_ARGS)}" in strip
