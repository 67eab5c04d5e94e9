"""Experiment configs: typed, validated before any work, errors as one line with exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from collage.cli import main
from collage.errors import UserError
from collage.experiment.config import load_config, parse_config
from collage.experiment.demo import DEMO_CONFIG

REPO = Path(__file__).resolve().parents[1]

DATA = """
[data]
source = "metaworld"
prior_tasks = ["door-open"]
target_tasks = ["door-lock"]
"""
MINIMAL = '[run]\nmethods = ["bc", "collage"]\n' + DATA


def test_shipped_configs_parse() -> None:
    demo = load_config(REPO / "configs" / "demo.toml")
    assert demo.run.methods == ("bc", "na-fusion", "collage", "collage-fallback")
    assert demo.data.metaworld is not None and demo.data.metaworld.target_demos == 5
    full = load_config(REPO / "configs" / "metaworld-ml45.toml")
    assert full.data.metaworld is not None and len(full.data.metaworld.prior_tasks) == 45
    assert len(full.run.seeds) == 3 and len(full.target_tasks) == 5
    libero = load_config(REPO / "configs" / "libero10.toml", check_paths=False)
    assert libero.data.files is not None and len(libero.target_tasks) == 10
    assert libero.eval.env == "libero" and libero.eval.suite == "libero_10"


def test_embedded_demo_is_configs_demo_toml() -> None:
    assert (REPO / "configs" / "demo.toml").read_text() == DEMO_CONFIG


def test_defaults_and_typed_sections() -> None:
    cfg = parse_config(MINIMAL)
    assert cfg.retrieval.k == 100 and cfg.retrieval.pattern == "strap"
    assert cfg.weighting.temperature == 2.0 and cfg.weighting.epochs == 100
    assert cfg.policy.profile == "cpu" and cfg.policy.model.embed_dim == 128
    assert cfg.eval.env == "metaworld"
    assert cfg.digest() == parse_config(MINIMAL + "\n# a comment\n").digest()
    assert cfg.digest() != parse_config(MINIMAL + "[retrieval]\nk = 50\n").digest()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('[run]\nmethods = ["bc", "strap"]', "unknown method 'strap'"),
        ("[retrieval]\nk = 0", r"\[retrieval\].k: must be >= 1"),
        ('[retrieval]\nk = "many"', "expected an integer"),
        ('[retrieval]\npattern = "diagonal"', "must be 'strap' or 'symmetric'"),
        ("[weighting]\ntemperature = -1.0", "temperature"),
        ("[policy.model]\nembed_dim = 100\nnum_heads = 3", "divisible"),
        ("[policy.train]\nseed = 3", "set by"),
        ("[retrieval]\nkk = 3", "unknown key 'kk'"),
        ("[eval]\nepisodes = 0", "episodes: must be >= 1"),
        ("[features.smell]\nencoder = 'nose'", "unknown modality 'smell'"),
        ("[bogus]\nx = 1", r"unknown section \[bogus\]"),
    ],
)
def test_bad_values_are_user_errors(extra: str, message: str) -> None:
    text = (DATA if extra.startswith("[run]") else MINIMAL) + "\n" + extra + "\n"
    with pytest.raises(UserError, match=message):
        parse_config(text)


def test_missing_dataset_is_reported(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        '[data]\nsource = "files"\nprior = ["libero90/"]\ntargets = ["t.hdf5"]\n'
        '[run]\nmethods = ["bc"]\n'
    )
    with pytest.raises(UserError, match="dataset 'libero90/' does not exist"):
        load_config(cfg)


def _cli_errors(tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> str:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    run_dir = tmp_path / "run"
    assert main(["run", str(cfg), "--run-dir", str(run_dir)]) == 2
    assert not run_dir.exists()  # nothing was started
    err = capsys.readouterr().err.strip()
    assert err.startswith("collage: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_cli_unknown_method_exit_2_before_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _cli_errors(tmp_path, MINIMAL.replace('"collage"', '"colage"'), capsys)
    assert "bad.toml" in err and "unknown method 'colage'" in err


def test_cli_missing_dataset_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = '[data]\nsource = "files"\nprior = ["nowhere"]\ntargets = ["t.hdf5"]\n'
    assert "does not exist" in _cli_errors(tmp_path, text, capsys)


def test_cli_bad_value_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "image_size" in _cli_errors(tmp_path, MINIMAL + "image_size = 4\n", capsys)


def test_cli_unknown_task_and_encoder_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _cli_errors(tmp_path, MINIMAL.replace('"door-open"', '"door-opne"'), capsys)
    assert "prior_tasks" in err and "door-opne" in err
    err = _cli_errors(tmp_path, MINIMAL + "[features.visual]\nencoder = 'clip'\n", capsys)
    assert "features.visual" in err and "clip" in err
    err = _cli_errors(tmp_path, MINIMAL + "[features.motion]\nepochz = 2\n", capsys)
    assert "epochz" in err


def test_missing_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "config file not found" in capsys.readouterr().err


def _files_config(tmp_path: Path, target: str, extra: str = "", demos: int = 2) -> str:
    from collage.data import write_robomimic
    from test_data_robomimic import make_episode

    for name in ("prior.hdf5", "target.hdf5"):
        if not (tmp_path / name).exists():
            write_robomimic(tmp_path / name, [make_episode(i) for i in range(2)])
    return (
        f'[run]\nmethods = ["bc"]\n[data]\nsource = "files"\nprior = ["prior.hdf5"]\n'
        f'targets = ["{target}"]\ntarget_demos = {demos}\n[eval]\nenv = "none"\n{extra}'
    )


def test_cli_user_files_are_opened_and_checked_before_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "text.hdf5").write_text("hello")
    err = _cli_errors(tmp_path, _files_config(tmp_path, "text.hdf5"), capsys)
    assert "[data].targets" in err and "not a readable HDF5 file" in err
    # an obs key the files lack (written out: unset, obs_keys fits the data)
    state = '[policy.model]\nobs_keys = ["state"]\n'
    err = _cli_errors(tmp_path, _files_config(tmp_path, "target.hdf5", state), capsys)
    assert "[policy.model].obs_keys" in err and "'state'" in err and "joint_pos" in err
    ok = '[policy.model]\nobs_keys = ["joint_pos"]\ncameras = ["wrist"]\n'
    err = _cli_errors(tmp_path, _files_config(tmp_path, "target.hdf5", ok), capsys)
    assert "[policy.model].cameras" in err and "'wrist'" in err
    # more target demos than the file has: found now, not after the data stage
    err = _cli_errors(tmp_path, _files_config(tmp_path, "target.hdf5", demos=3), capsys)
    assert "[data].target_demos" in err and "has 2 episodes" in err


def test_target_inside_the_prior_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _files_config(tmp_path, "target.hdf5")
    err = _cli_errors(tmp_path, _files_config(tmp_path, "prior.hdf5"), capsys)
    assert "[data].targets" in err and "inside the prior" in err
    (tmp_path / "folder").mkdir()
    (tmp_path / "target.hdf5").rename(tmp_path / "folder" / "t.hdf5")
    text = _files_config(tmp_path, "folder/t.hdf5").replace('"prior.hdf5"', '"folder"')
    err = _cli_errors(tmp_path, text, capsys)
    assert "inside the prior" in err
    # a copy of the target elsewhere in the prior: the same demonstrations
    (tmp_path / "prior2").mkdir()
    import shutil

    shutil.copy(tmp_path / "folder" / "t.hdf5", tmp_path / "prior2" / "copy.hdf5")
    lowdim = '[policy.model]\nobs_keys = ["joint_pos"]\n'
    text = _files_config(tmp_path, "folder/t.hdf5", lowdim).replace('"prior.hdf5"', '"prior2"')
    err = _cli_errors(tmp_path, text, capsys)
    assert "is a copy of the target demonstration" in err


def test_cli_unused_feature_section_and_run_dir_are_checked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bc_only = '[run]\nmethods = ["bc"]\n' + DATA
    err = _cli_errors(tmp_path, bc_only + "[features.shape]\nencoder = 'pointnet3'\n", capsys)
    assert "[features.shape]" in err and "pointnet3" in err
    err = _cli_errors(tmp_path, bc_only + "[features.visual]\nimage_size = 'big'\n", capsys)
    assert "[features.visual].image_size: expected an integer" in err
    err = _cli_errors(tmp_path, MINIMAL + "[weighting]\ntemperature = 0.0\n", capsys)
    assert err.count("bad.toml") == 1 and "[weighting].temperature: must be > 0" in err
    cfg = tmp_path / "good.toml"
    cfg.write_text(MINIMAL)
    (tmp_path / "afile").write_text("x")
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "afile" / "run")]) == 2
    assert "afile is a file, not a folder" in capsys.readouterr().err


def test_run_cache_is_relative_to_the_config_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.experiment.runner import Runner

    folder = tmp_path / "configs"
    folder.mkdir()
    cfg = folder / "c.toml"
    cfg.write_text(MINIMAL.replace("[run]\n", '[run]\ncache = "shared-cache"\n'))
    monkeypatch.chdir(tmp_path)
    runner = Runner(load_config(cfg), tmp_path / "run")
    assert runner.store.root == folder / "shared-cache"
    (folder / "afile").write_text("x")
    cfg.write_text(MINIMAL.replace("[run]\n", '[run]\ncache = "afile/c"\n'))
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "run")]) == 2
    assert "afile is a file, not a folder" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_feature_devices_default_to_the_run_device() -> None:
    cfg = parse_config(MINIMAL)
    assert cfg.run.device == "cpu" and {e.device for e in cfg.features.values()} == {"cpu"}
    gpu = parse_config(
        MINIMAL,
        overrides=[
            "run.device='cuda'",
            "features.motion.device='cpu'",
            "features.shape.device='cuda:1'",
        ],
    )
    devices = {name: e.device for name, e in gpu.features.items()}
    assert devices["visual"] == devices["language"] == "cuda"
    assert devices["motion"] == "cpu" and devices["shape"] == "cuda:1"
    assert "device" not in gpu.features["shape"].options  # not an encoder option
    assert gpu.to_dict()["features"]["shape"]["device"] == "cuda:1"
    assert gpu.digest() != parse_config(MINIMAL, overrides=["run.device='cuda'"]).digest()
    with pytest.raises(UserError, match=r"\[features.visual\].device: string should match"):
        parse_config(MINIMAL + "[features.visual]\ndevice = 'gpu'\n")
    with pytest.raises(UserError, match=r"\[features.visual\].device: expected a string"):
        parse_config(MINIMAL + "[features.visual]\ndevice = 0\n")


def test_leave_one_out_needs_enough_target_demos(tmp_path) -> None:
    from collage.experiment.config import parse_config
    from collage.experiment.runner import Runner

    base = """
[run]
methods = {methods}
[data]
source = "metaworld"
prior_tasks = ["door-open"]
target_tasks = ["door-lock"]
target_demos = {n}
[eval]
offline = {offline}
"""

    def check(methods: str, n: int, offline: str) -> None:
        cfg = parse_config(base.format(methods=methods, n=n, offline=offline), "x.toml")
        Runner(cfg, tmp_path / "run").validate()

    check('["bc"]', 1, "false")
    check('["collage-fallback"]', 2, "false")
    check('["collage-fallback"]', 3, "true")
    with pytest.raises(UserError, match="offline evaluation's leave-one-out folds need"):
        check('["bc"]', 1, "true")
    with pytest.raises(UserError, match=r"collage-fallback \(D_target scored leave-one-out\)"):
        check('["collage-fallback"]', 1, "false")
    with pytest.raises(UserError, match=r"inside each offline fold.*at least 3"):
        check('["collage-fallback"]', 2, "true")
