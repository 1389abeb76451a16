"""rise-view on a real frame: the PNG, the numbers (checked against direct computations), the PLY, warnings."""

from __future__ import annotations

import io
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rise_serve.export import view_cli
from rise_serve.export.view_render import render_png
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import prepare_frame
from rise_serve.protocol.recordings.reader import RecordedFrames

DPI = 40  # small images: the test checks content, not looks


def view_args(ckpt, frames, out, *extra):
    return [
        "--ckpt",
        str(ckpt),
        "--engine",
        "eager",
        "--frames",
        str(frames),
        "--out",
        str(out),
        "--dpi",
        str(DPI),
        *extra,
    ]


@pytest.fixture(scope="module")
def pipeline(golden_ckpt, frames_dir, tmp_path_factory):
    args = view_cli.build_parser().parse_args(
        view_args(golden_ckpt, frames_dir, tmp_path_factory.mktemp("v") / "x.png")
    )
    return view_cli.build_pipeline(view_cli.build_config(view_cli.ViewConfig, args))


def scene_for(pipeline, frames, *extra, tmp_path):
    args = view_cli.build_parser().parse_args(view_args("unused", frames, tmp_path / "v.png", *extra))
    config = view_cli.build_config(view_cli.ViewConfig, args)
    source, noise = view_cli.read_input(replace(config, ckpt=frames))  # read_input checks that --ckpt exists
    return view_cli.view_scene(config, pipeline, source, noise, None)


def orange_pixels(png: bytes) -> int:
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(np.count_nonzero((r > 200) & (g > 80) & (g < 200) & (b < 110) & (r - b > 120)))


def test_rise_view_draws_a_real_frame_with_the_right_numbers(golden_ckpt, frames_dir, tmp_path, capsys, pipeline):
    out, ply = tmp_path / "view.png", tmp_path / "view.ply"
    assert view_cli.main(view_args(golden_ckpt, frames_dir, out, "--index", "3", "--ply", str(ply))) == 0
    printed = capsys.readouterr().out
    found = re.search(r"(\d+) of (\d+) points in the workspace, (\d+) voxels, (\d+) token cells, (\d+) tokens", printed)
    assert found, printed
    inside, points, voxels, cells, tokens = map(int, found.groups())
    frame = RecordedFrames(frames_dir).frame(3)
    metres = frame.depth.astype(np.float64) * frame.depth_scale
    assert points == np.count_nonzero((metres > 0) & (metres < 3.0))  # open3d's depth_trunc rule, directly
    assert 0.9 * points < inside <= points  # a tabletop frame from 0.3-0.6 m sits in the 1 m box
    assert voxels == len(prepare_frame(frame, ProcessingConfig()))
    # the cells drawn are the encoder's: with at most 100 of them the model keeps every one as a token
    assert cells <= 100 and tokens == cells > 5
    assert "warning" not in printed
    png = out.read_bytes()
    assert Image.open(out).size[0] == 19 * DPI
    scene = scene_for(pipeline, frames_dir, "--index", "3", tmp_path=tmp_path)
    assert len(scene.cells) == cells
    without_cells = render_png(replace(scene, cells=scene.cells[:0]), dpi=DPI)
    assert orange_pixels(png) > orange_pixels(without_cells) + 300, "the token cells (orange) are drawn"
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(ply))
    xyz, rgb = np.asarray(cloud.points), np.asarray(cloud.colors)
    assert len(xyz) > voxels  # the cloud, then the trajectory's path
    prepared = prepare_frame(frame, ProcessingConfig())
    assert np.allclose(xyz[:voxels], prepared.feats[:, :3], atol=1e-6)
    true_rgb = prepared.feats[:, 3:] * np.array([0.229, 0.224, 0.225]) + np.array([0.485, 0.456, 0.406])
    assert np.allclose(rgb[:voxels], true_rgb, atol=1 / 255 + 1e-6)


def test_millimetres_read_as_metres_are_drawn_with_a_depth_scale_warning(pipeline, frames_dir, tmp_path):
    wrong = tmp_path / "frames"
    for part in ("color", "depth"):
        (wrong / part).mkdir(parents=True)
        shutil.copy(frames_dir / part / "000000.png", wrong / part)
    meta = json.loads((frames_dir / "intrinsics.json").read_text())
    (wrong / "intrinsics.json").write_text(json.dumps({**meta, "depth_scale": 1.0}))
    scene = scene_for(pipeline, wrong, tmp_path=tmp_path)
    assert scene.diagnostics.codes == ("depth_scale",)
    assert len(scene.actions) == 0 and scene.diagnostics.tokens is None  # nothing within 3 m: the model did not run
    assert render_png(scene, dpi=DPI).startswith(b"\x89PNG")


def test_a_title_with_dollar_signs_is_drawn_as_text(pipeline, frames_dir, tmp_path):
    # ids come from robots: "$...$" is matplotlib's mathtext, where an unknown command raised
    scene = replace(scene_for(pipeline, frames_dir, tmp_path=tmp_path), title=r"robot mt$\undefinedcmd$, request $^^^$")
    assert render_png(scene, dpi=DPI).startswith(b"\x89PNG")


def test_a_workspace_beside_the_scene_is_drawn_with_a_workspace_warning(pipeline, frames_dir, tmp_path):
    # the scene spans x = -0.35..0.35 m at its depth: a box at x 0.5..1.5 m keeps nothing
    scene = scene_for(
        pipeline,
        frames_dir,
        "--workspace-min",
        "0.5",
        "-0.5",
        "0",
        "--workspace-max",
        "1.5",
        "0.5",
        "1",
        tmp_path=tmp_path,
    )
    assert scene.diagnostics.codes == ("few_points_in_workspace",)
    assert scene.diagnostics.points_in_workspace == 0 and scene.workspace_min == (0.5, -0.5, 0.0)
    # its PLY has no trajectory to draw: written with what there is (it raised on the empty chunk)
    from rise_serve.export.ply import scene_points, write_ply

    xyz, rgb = scene_points(scene)
    assert len(xyz) == len(rgb) == len(scene.cloud_xyz) == 0
    write_ply(tmp_path / "empty.ply", xyz, rgb)
    assert (tmp_path / "empty.ply").read_bytes().startswith(b"ply")


def test_the_view_of_a_checkpoint_warns_as_its_server_would_with_every_engine():
    """The few-tokens threshold follows the model's training record: a bundle's, or with
    --engine eager (no bundle) the checkpoint's rise-config.json; eager used the general one."""
    from rise_serve.export.view_cli import training_record
    from rise_serve.model.checkpoint import load_policy
    from rise_serve.model.diagnostics import FEW_TOKENS, few_tokens_below
    from rise_serve.model.inference import EagerPipeline

    demo = Path(__file__).resolve().parents[1] / "server" / "demo_model" / "rise-demo.ckpt"
    eager = EagerPipeline(load_policy(demo), ProcessingConfig())  # no bundle: the record is beside the checkpoint
    assert few_tokens_below(training_record(eager, demo)) == 3 < FEW_TOKENS  # the demo model saw 3-token frames
    assert few_tokens_below(training_record(eager, None)) == FEW_TOKENS
