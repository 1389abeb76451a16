"""Every command line is generated from its config dataclasses: each field has a flag, --help
shows the dataclass's default, and parsing no options gives the dataclass's defaults."""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import types
import typing
from pathlib import Path

import pytest

from rise_serve.client.loadtest import cli as load_cli
from rise_serve.client.loadtest.config import LoadConfig, Objectives
from rise_serve.client.sim import cli as sim_cli
from rise_serve.client.sim import demo_cli
from rise_serve.client.sim.demo import DemoConfig
from rise_serve.client.sim.record import RecordConfig as SimRecordConfig
from rise_serve.export import cli as export_cli
from rise_serve.export import infer_cli, view_cli
from rise_serve.export.runtime_options import RuntimeOptions
from rise_serve.export.settings import ExportSettings
from rise_serve.model.train import cli as train_cli
from rise_serve.model.train.config import TrainConfig
from rise_serve.protocol.arguments import in_flag_terms
from rise_serve.protocol.recordings import cli as record_cli
from rise_serve.server import cli as serve_cli
from rise_serve.server import router

# (program, module, its config dataclasses, the arguments it requires)
CLIS = [
    ("rise-serve", serve_cli, [serve_cli.ServeConfig], []),
    ("rise-export", export_cli, [ExportSettings], ["--ckpt", "a.ckpt", "--out", "a.rise"]),
    ("rise-infer", infer_cli, [infer_cli.InferConfig], ["--ckpt", "a.ckpt", "--out", "o.npz", "--frames", "f"]),
    ("rise-view", view_cli, [view_cli.ViewConfig], ["--ckpt", "a.ckpt", "--out", "v.png", "--frames", "f"]),
    ("rise-load", load_cli, [LoadConfig, Objectives], ["--frames", "f", "--transport", "zenoh"]),
    ("rise-router", router, [router.RouterConfig], []),
    ("rise-record", record_cli, [record_cli.RecordConfig], ["--out", "d", "--frames", "3"]),
    ("rise-train", train_cli, [TrainConfig], ["--data", "d", "--ckpt-dir", "c"]),
    ("rise-demo", demo_cli, [DemoConfig], []),
    ("rise-sim", sim_cli, [SimRecordConfig], ["--out", "d"]),  # its `record` command (record_parser below)
]
IDS = [name for name, *_ in CLIS]


def parser_of(module) -> argparse.ArgumentParser:
    """The parser with the flags: rise-sim's is its `record` command's."""
    parser = module.build_parser()
    if module is sim_cli:
        (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        parser = commands.choices["record"]
    return parser


def leaf_fields(cls: type) -> list[tuple[dataclasses.Field, typing.Any]]:
    """(field, type) of every option, nested config dataclasses flattened (unless kept off the command line)."""
    hints = typing.get_type_hints(cls)
    found = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            if f.metadata.get("cli", True):
                found += leaf_fields(hints[f.name])
        elif f.metadata.get("cli", True):
            found.append((f, hints[f.name]))
    return found


def default_of(f: dataclasses.Field) -> typing.Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


def expected_flag(f: dataclasses.Field) -> str:
    """The naming rule the README promises: --field-name, --no-field-name for a bool that is on by default."""
    if f.metadata.get("flag"):
        return f.metadata["flag"]
    flag = "--" + f.name.replace("_", "-")
    return "--no-" + flag[2:] if default_of(f) is True else flag


def value_type(hint: typing.Any) -> tuple[bool, type]:
    """(is a tuple, element type) with Optional removed."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        hint = args[0]
    if typing.get_origin(hint) is tuple:
        return True, typing.get_args(hint)[0]
    return False, hint


def help_lines(module, monkeypatch) -> dict[str, str]:
    """--help, one line per flag, keyed by the flag (a wide COLUMNS keeps argparse from wrapping;
    a long flag still puts its help on the next line, which is joined back)."""
    monkeypatch.setenv("COLUMNS", "10000")
    lines: dict[str, str] = {}
    flag = None
    for line in parser_of(module).format_help().splitlines():
        words = line.split()
        if line.startswith("  --"):  # an option (the description and the examples are indented otherwise)
            flag = words[0].rstrip(",")
            if flag in lines:  # an example in the epilog, after the options
                flag = None
                continue
            lines[flag] = line
        elif flag is not None and line.startswith("   ") and words:
            lines[flag] += " " + line.strip()
        else:
            flag = None
    return lines


@pytest.mark.parametrize(("name", "module", "configs", "required"), CLIS, ids=IDS)
def test_every_field_has_a_flag_and_help_shows_its_default(name, module, configs, required, monkeypatch):
    monkeypatch.delenv("RISE_SERVE_TOKEN", raising=False)
    lines = help_lines(module, monkeypatch)
    checked = 0
    for config in configs:
        for f, hint in leaf_fields(config):
            flag = expected_flag(f)
            assert flag in lines, f"{name}: {config.__name__}.{f.name} has no {flag} in --help"
            line, default = lines[flag], default_of(f)
            assert f.metadata["help"].split()[0] in line, f"{name} {flag}: the field's help text is not shown"
            shown = line.split("(default: ")[1].rstrip(")") if "(default: " in line else None
            if f.metadata.get("env"):
                assert shown == f"${f.metadata['env']}", line
                continue
            if default is dataclasses.MISSING or default is None or default == () or isinstance(default, bool):
                assert shown is None, f"{name} {flag}: shows a default the dataclass does not have: {line}"
                continue
            assert shown is not None, f"{name} {flag}: --help does not show the default {default!r}"
            is_tuple, kind = value_type(hint)
            value = tuple(kind(v) for v in shown.split()) if is_tuple else kind(shown)
            assert value == default, f"{name} {flag}: --help says {shown!r}, the dataclass {default!r}"
            checked += 1
    assert checked >= 1


@pytest.mark.parametrize(("name", "module", "configs", "required"), CLIS, ids=IDS)
def test_no_options_give_the_dataclass_defaults(name, module, configs, required, monkeypatch):
    monkeypatch.delenv("RISE_SERVE_TOKEN", raising=False)
    args = parser_of(module).parse_args(required)
    from rise_serve.protocol.arguments import build_config

    for config in configs:
        built = build_config(config, args)
        given = {
            f.name: getattr(built, f.name)
            for f in dataclasses.fields(config)
            if default_of(f) is dataclasses.MISSING or f.metadata.get("one_of") is not None
        }
        assert built == config(**given), f"{name}: a flag's default differs from {config.__name__}'s"


@pytest.mark.parametrize(("name", "module", "configs", "required"), CLIS, ids=IDS)
def test_every_flag_has_help_and_shows_the_default_it_has(name, module, configs, required, monkeypatch):
    """Also the flags added by hand (--log-level, --quiet, rise-export's --ckpt/--out)."""
    monkeypatch.delenv("RISE_SERVE_TOKEN", raising=False)
    for action in parser_of(module)._actions:
        if not action.option_strings or action.dest == "help":
            continue
        flag = action.option_strings[0]
        assert action.help and len(action.help) > 10, f"{name} {flag} has no help"
        if action.nargs == 0 or action.default in (None, (), [], False, argparse.SUPPRESS):
            continue  # a switch, or nothing to show
        assert "(default: " in action.help, f"{name} {flag}: --help does not say its default {action.default!r}"


def serve(*argv: str) -> serve_cli.ServeConfig:
    return serve_cli.config_from_args(serve_cli.build_parser().parse_args(list(argv)))


def test_rise_serve_flags_keep_their_meaning(monkeypatch):
    monkeypatch.delenv("RISE_SERVE_TOKEN", raising=False)
    default = serve()
    assert default.http == "127.0.0.1:8000" and default.zenoh_listen == ("tcp/127.0.0.1:7447",)
    assert default.zenoh_mode == "peer" and default.engine.max_batch == 8 and default.max_payload_mb == 16.0
    assert serve("--no-http").http is None and serve("--no-zenoh").zenoh is False
    routed = serve("--zenoh-connect", "tcp/router:7447")
    assert routed.zenoh_listen == () and routed.zenoh_connect == ("tcp/router:7447",) and routed.zenoh_mode == "client"
    both = serve("--zenoh-listen", "tcp/0.0.0.0:1", "--zenoh-listen", "tcp/0.0.0.0:2", "--zenoh-connect", "tcp/r:3")
    assert both.zenoh_listen == ("tcp/0.0.0.0:1", "tcp/0.0.0.0:2") and both.zenoh_mode == "peer"
    tuned = serve("--queue", "4", "--max-batch", "2", "--threads", "3", "--device", "cpu", "--max-payload-mb", "4")
    assert (tuned.engine.queue_size, tuned.engine.max_batch, tuned.runtime.threads) == (4, 2, 3)
    assert tuned.max_payload_mb == 4.0 and serve("--legacy-ranges").legacy_ranges is True
    monkeypatch.setenv("RISE_SERVE_TOKEN", "from-env")
    assert serve().token == "from-env" and serve("--token", "flag").token == "flag"


def test_other_flags_keep_their_meaning(tmp_path):
    export = export_cli.build_parser().parse_args(
        ["--ckpt", "a", "--out", "b", "--legacy-ranges", "--diffusion", "step"]
    )
    settings = export_cli.build_config(ExportSettings, export)
    assert (settings.preset, settings.design) == ("legacy-2024", "step")
    load = load_cli.config_from_args(
        load_cli.build_parser().parse_args(["--frames", "f", "--transport", "http", "--robots", "1", "2", "4"])
    )
    assert load.robots == (1, 2, 4) and load.server == "http://127.0.0.1:8000"
    config = tmp_path / "router.json5"
    config.write_text("{}")
    routed = router.config_from_args(router.build_parser().parse_args(["--config", str(config)]))
    assert routed.listen == () and routed.config == config
    assert router.config_from_args(router.build_parser().parse_args([])).listen == ("tcp/0.0.0.0:7447",)


def test_bad_values_are_refused_with_the_dataclass_reason(tmp_path, capsys):
    out = tmp_path / "o.npz"
    assert infer_cli.main(["--ckpt", "a", "--out", str(out), "--frames", "f", "--opset", "3"]) == 2
    assert "opset must be between 17 and 20" in capsys.readouterr().err
    for wrong in (tmp_path, tmp_path / "chunk.npy"):  # numpy would write chunk.npy.npz or <dir>.npz
        assert infer_cli.main(["--ckpt", "a", "--out", str(wrong), "--frames", "f"]) == 2
        assert "--out must name a .npz file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        infer_cli.build_parser().parse_args(["--ckpt", "a", "--out", str(out)])
    assert stop.value.code == 2 and "--frames" in capsys.readouterr().err


def test_command_lines_build_without_torch_onnxruntime_or_open3d():
    """--help stays fast: no CLI module loads the heavy libraries before its arguments are valid."""
    modules = [module.__name__ for _, module, _, _ in CLIS]
    check = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name).build_parser().format_help()\n"
        "print(sorted(m for m in ('torch', 'onnxruntime', 'open3d', 'onnx') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout


def test_every_cli_is_covered():
    scripts = Path(__file__).resolve().parents[1].joinpath("pyproject.toml").read_text()
    listed = {line.split("=")[0].strip() for line in scripts.splitlines() if line.startswith("rise-")}
    assert listed == set(IDS)


@pytest.mark.parametrize(("level", "shown"), [("INFO", False), ("DEBUG", True)])
def test_commands_do_not_log_every_http_exchange_at_info(level, shown):
    """rise-view --server printed httpx's 'HTTP Request: GET ...' lines among its own."""
    script = (
        "import logging, httpx\n"
        "from rise_serve.protocol.command_line import configure_logging\n"
        f"configure_logging({level!r})\n"
        "logging.getLogger('rise_serve.test').info('own line')\n"
        "client = httpx.Client(transport=httpx.MockTransport(lambda request: httpx.Response(200)))\n"
        "client.get('http://server.test/v1/metadata')\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True)
    assert "own line" in result.stderr
    assert ("HTTP Request: GET http://server.test/v1/metadata" in result.stderr) is shown, result.stderr


def test_a_refused_value_is_named_by_its_flag_on_the_command_line(capsys):
    assert serve_cli.main(["--max-batch", "0"]) == 2
    assert "--max-batch, --queue and --preprocess-threads must be at least 1" in capsys.readouterr().err
    # written for Python users, the message names fields; values in quotes and flags are left alone
    text = "threads and encoder_threads must be >= 0, got 'frame_threads'; --frame-threads, frame_threads"
    assert in_flag_terms(text, RuntimeOptions) == (
        "--threads and --encoder-threads must be >= 0, got 'frame_threads'; --frame-threads, --frame-threads"
    )
    # one-word names are plain words too: only as the message's subject are they flags
    assert in_flag_terms("the device has no threads", RuntimeOptions) == "the device has no threads"
    assert in_flag_terms("device must be 'cpu' or 'cuda'", RuntimeOptions) == "--device must be 'cpu' or 'cuda'"


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="with one core the affinity and the machine agree")
def test_the_default_thread_count_follows_the_cpu_affinity():
    """A server pinned to one core (taskset, a container's cpuset) sizes its pools to that core, not to the machine."""
    script = (
        "import os\n"
        "from rise_serve.export.runtime_options import RuntimeOptions\n"
        "os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})\n"
        "options = RuntimeOptions()\n"
        "print(options.resolved_threads(), options.resolved_frame_threads(), os.cpu_count())\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True)
    threads, frame_threads, machine = map(int, result.stdout.split())
    assert threads == frame_threads == 1, (threads, frame_threads, machine)
