"""Backends and any config field selected from the CLI (`every9d init --recon-backend/--set ...`)."""

import subprocess
import sys

import pytest

from every9d.errors import InputError
from every9d.pipeline.config import PipelineConfig, parse_overrides


def test_parse_overrides_builds_nested_sections():
    cfg = parse_overrides(
        ["reconstruction.backend=colmap", "alignment.n_hypotheses=50", "features.backend_options.path=/models/dino"],
        base={"alignment": {"appearance_weight": 0.3}},
    )
    assert cfg == {
        "reconstruction": {"backend": "colmap"},
        "alignment": {"appearance_weight": 0.3, "n_hypotheses": 50},
        "features": {"backend_options": {"path": "/models/dino"}},
    }
    configs = PipelineConfig.from_dict(cfg)
    assert configs.reconstruction.backend == "colmap"
    assert configs.alignment.n_hypotheses == 50 and configs.alignment.appearance_weight == 0.3
    assert configs.features.backend_options == {"path": "/models/dino"}
    assert configs.surface.target_vertices == 500  # an untouched section keeps its defaults


@pytest.mark.parametrize(
    "bad, match",
    [
        ("alignment.n_hypotheses", "SECTION.FIELD=VALUE"),
        ("nosuch.x=1", "unknown section"),
        ("alignment.nosuch=1", "nosuch"),
        ("features.backend=nosuch", "unknown feature backend 'nosuch'.*efficientnet-lite0"),
        ("features.pca_mode=sideways", "FeatureConfig.pca_mode: expected one of 'fixed', 'video'"),
        (
            "reconstruction.backend=sfm9000",
            "unknown reconstruction backend.*experimental, never run end to end: vggsfm, vggt",
        ),
        # a JSON scalar of the wrong type names the field (a string is truthy: it would pass for true)
        ("kmeans.center=maybe", r"--set.kmeans.center: KMeansConfig.center expects bool, got 'maybe'"),
        ("multi.verified=0.5", "MultiConfig.verified expects int, got 0.5"),
        ("multi.verified=true", "MultiConfig.verified expects int, got True"),
        ("alignment.n_hypotheses=null", "AlignConfig.n_hypotheses expects int, got None"),
        ("kmeans.n_init=ten", "KMeansConfig.n_init expects int or null, got 'ten'"),
    ],
)
def test_parse_overrides_errors(bad, match):
    with pytest.raises(InputError, match=match):
        parse_overrides([bad])


def test_scalar_fields_take_their_json_types():
    pc = PipelineConfig.from_dict(
        parse_overrides(["kmeans.center=false", "multi.verified=2", "alignment.appearance_weight=0.1"])
    )
    assert pc.kmeans.center is False and pc.multi.verified == 2 and pc.alignment.appearance_weight == 0.1
    assert (
        PipelineConfig.from_dict(parse_overrides(["reconstruction.mask_fraction=1"])).reconstruction.mask_fraction == 1
    )


def test_init_records_cli_backends(tmp_path):
    from every9d.data.synthetic import SynthConfig, generate_world
    from every9d.pipeline.workspace import Workspace

    world = tmp_path / "world"
    generate_world(
        world, SynthConfig(categories=("bowl",), videos_per_category=1, frames=4, size=48, n_bad=0, progress=False)
    )
    ws = tmp_path / "ws"
    cmd = [
        sys.executable,
        "-m",
        "every9d.cli.app",
        "init",
        str(ws),
        "--data",
        str(world),
        "--format",
        "synth",
        "--recon-backend",
        "colmap",
        "--feature-backend",
        "rgb",
        "--set",
        "alignment.n_hypotheses=64",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    configs = PipelineConfig.from_dict(Workspace.open(ws).config)
    assert configs.reconstruction.backend == "colmap"
    assert configs.features.backend == "rgb"
    assert configs.alignment.n_hypotheses == 64
    res = subprocess.run(cmd[:-2] + ["--set", "alignment.bogus=1"], capture_output=True, text=True)
    assert res.returncode == 2 and "bogus" in res.stderr


def test_init_data_options_and_check(tmp_path):
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.data.synthetic import SynthConfig, generate_world
    from every9d.pipeline.workspace import Workspace

    world = tmp_path / "world"
    generate_world(
        world, SynthConfig(categories=("bowl",), videos_per_category=2, frames=6, size=40, n_bad=0, progress=False)
    )
    r = CliRunner().invoke(app, ["init", str(tmp_path / "unused"), "--data", str(world), "--check"])
    assert r.exit_code == 0, r.output
    assert "2 sequences on disk" in r.output and r.output.strip().endswith("ok: all 2 sequences load")
    assert not (tmp_path / "unused").exists()  # --check creates nothing
    r = CliRunner().invoke(
        app,
        [
            "init",
            str(tmp_path / "ws"),
            "--data",
            str(world),
            "--depths",
            "off",
            "--load-stride",
            "2",
            "--max-frames",  # the flag's old spelling still works
            "2",
            "--no-undistort",
        ],
    )
    assert r.exit_code == 0, r.output
    cfg = PipelineConfig.from_dict(Workspace.open(tmp_path / "ws").config).data
    assert (cfg.depths, cfg.load_stride, cfg.load_frames, cfg.undistort) == ("off", 2, 2, False)
    assert {v.n_frames for v in Workspace.open(tmp_path / "ws").videos()} == {2}  # the loader applied them
    r = CliRunner().invoke(app, ["init", str(tmp_path / "ws2"), "--data", str(world), "--depths", "sometimes"])
    assert isinstance(r.exception, InputError) and "data.depths: expected one of auto, on, off" in str(r.exception)


@pytest.mark.parametrize(
    "old,new",
    [
        ("alignment.alpha", "alignment.appearance_weight"),
        ("data.frame_stride", "data.load_stride"),
        ("data.max_frames", "data.load_frames"),
        ("reconstruction.n_frames", "reconstruction.sample_frames"),
        ("features.max_frames", "features.projection_frames"),
    ],
)
def test_a_renamed_field_names_its_new_name(old, new):
    with pytest.raises(InputError, match=rf"^--set {old}: renamed to {new}$"):
        parse_overrides([f"{old}=2"])
    from every9d.pipeline.config import migrate_overrides

    old = {"alignment": {"alpha": 0.1}, "surface": {"alpha": 0.02}}
    assert migrate_overrides(old) == {"alignment": {"appearance_weight": 0.1}, "surface": {"alpha": 0.02}}
    assert old == {"alignment": {"alpha": 0.1}, "surface": {"alpha": 0.02}}  # a copy
