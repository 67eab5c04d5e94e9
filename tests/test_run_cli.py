"""`collage run` as a user meets it: --dry-run, --set, fused modalities checked against
the data, resources in the plan, a run folder that belongs to one configuration."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from collage.cli import main
from collage.data import write_robomimic
from test_data_robomimic import make_episode

TINY = """
[run]
methods = {methods}
seeds = [0]
executor = "inline"
{run_extra}
[data]
source = "files"
prior = ["prior.hdf5"]
targets = ["target.hdf5"]
target_demos = 2

[features.visual]
image_size = 32

[retrieval]
k = 2

[weighting]
epochs = 1

[policy]
profile = "cpu"

[policy.model]
obs_keys = ["joint_pos"]
embed_dim = 16
num_heads = 2
num_layers = 1
lowdim_hidden = 16
frame_stack = 2
action_chunk = 2

[policy.train]
steps = 3
batch_size = 4
checkpoint_every = 10

[eval]
env = "none"
"""


@pytest.fixture()
def rgb_only(tmp_path: Path) -> Path:
    """A prior and a target with RGB and instructions but no depth or masks (like Bridge,
    DROID or the official LIBERO files)."""
    write_robomimic(
        tmp_path / "prior.hdf5",
        [make_episode(i, t=12, rich=False, instruction=f"task {i % 2}") for i in range(4)],
    )
    write_robomimic(
        tmp_path / "target.hdf5",
        [make_episode(10 + i, t=12, rich=False, instruction="task 0") for i in range(2)],
    )
    return tmp_path


def _config(folder: Path, methods: str, run_extra: str = "") -> Path:
    cfg = folder / "exp.toml"
    cfg.write_text(TINY.format(methods=methods, run_extra=run_extra))
    return cfg


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_fused_modalities_are_checked_against_the_data(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(rgb_only, '["bc", "na-fusion", "collage"]')
    # (offline folds, which env = "none" turns on, would repeat the references per fold)
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--set", "eval.offline=false"]
    # an explicit fuse the data cannot serve is one line naming the fix
    assert main([*run, "--set", "run.fuse=['visual', 'shape']", "--dry-run"]) == 2
    err = _one_line_error(capsys)
    assert "na-fusion, collage use(s) the shape modality" in err
    assert "depth, segmentation masks and intrinsics" in err and "set [run].fuse" in err
    assert not (rgb_only / "run").exists()
    # unset, fuse takes the modalities every dataset serves, and says what it left out
    assert main([*run, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert (
        "[run].fuse (unset): visual, motion, language; left out shape (needs a camera with "
        f"depth, segmentation masks and intrinsics; {rgb_only / 'prior.hdf5'} has none)"
    ) in out
    refs = [line.split()[-1] for line in out.splitlines() if line.startswith("reference")]
    assert sorted(refs) == ["language", "motion", "visual"]
    fused = '--set=run.fuse=["visual", "language"]'
    assert main([*run, fused, "--dry-run"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines()[2:]]
    kinds = [r[0] for r in rows]
    assert kinds.count("reference") == 2 and "fit" not in kinds
    assert all(r[2] == "todo" for r in rows)  # nothing is cached yet
    assert {r[-1] for r in rows if r[0] == "reference"} == {"visual", "language"}
    assert not (rgb_only / "run").exists()  # a dry run writes nothing


def test_collage_runs_on_the_modalities_the_data_has(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(
        rgb_only, '["visual", "collage", "collage-fallback"]', 'fuse = ["visual", "language"]'
    )
    no_folds = ["--set", "eval.offline=false"]  # one reference per modality, one training
    assert (
        main(["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--no-report", *no_folds]) == 0
    )
    import json

    from collage.experiment.results import RunResults

    results = RunResults.load(rgb_only / "run")
    weights = {w.method: w for w in results.weights}
    assert set(weights["collage"].weights) == {"visual", "language"}
    # the fallback also weighs D_target alone, scored leave-one-out
    assert set(weights["collage-fallback"].weights) == {"visual", "language", "target"}
    for w in weights.values():
        assert sum(w.weights.values()) == pytest.approx(1.0)
    # the two share the modalities' reference policies (one stage each), in the user's
    # cache (conftest points COLLAGE_CACHE at the test's own folder), not the run folder
    cache = Path(os.environ["COLLAGE_CACHE"])
    assert not (rgb_only / "run" / "cache").exists()
    refs = [
        json.loads(p.read_text())["params"]["modality"]
        for p in (cache / "reference").glob("*/_stage.json")
    ]
    assert sorted(refs) == ["language", "target", "visual"]
    trained = sorted((cache / "train").glob("*/policy/policy.json"))
    assert len(trained) == 3
    groups = [json.loads((p.parent / "config.json").read_text())["groups"] for p in trained]
    assert ["visual", "language", "target"] in groups
    # outputs.json names the stage folders outside the run folder by their absolute
    # paths; the checkpoints are in the run folder, hard links to the cache's files
    from collage.policy.catalog import RunOutputs

    for p in RunOutputs.load(rgb_only / "run").policies:
        assert Path(p.stage).is_relative_to(cache.resolve()) and Path(p.stage).is_dir()
        model = rgb_only / "run" / p.checkpoint / "model.safetensors"
        assert p.link == "hardlink" and model.stat().st_nlink == 2
        assert all(Path(s.retrieved).is_file() for s in p.sets)
    # the run folder belongs to this configuration: another one is refused
    capsys.readouterr()
    other = [
        "run",
        str(cfg),
        "--run-dir",
        str(rgb_only / "run"),
        "--set",
        "retrieval.k=3",
        *no_folds,
    ]
    assert main(other) == 2
    assert "different configuration" in _one_line_error(capsys)

    # ... but a dry run of it shows what it would run, and writes nothing
    def listing() -> list[Path]:  # the fingerprint memo (conftest: in tmp_path) may grow
        return sorted(
            p.relative_to(rgb_only)
            for p in rgb_only.rglob("*")
            if not p.name.startswith("fingerprints.sqlite3")
        )

    before = listing()
    assert main([*other, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "holds a run of a different configuration" in out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["retrieve"]]
    assert rows and all(r[2] == "todo" for r in rows)  # k changed: every retrieval reruns
    segs = [line.split() for line in out.splitlines() if line.split()[:1] == ["segment"]]
    assert segs and all(r[2] == "cached" for r in segs)  # upstream of k: reused
    assert listing() == before


def test_unset_methods_and_obs_keys_fit_the_data(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A first run names only its data: the methods the data serves, the low-dim keys
    prior and target share (the data has no `state`, the old default), each printed."""
    cfg = rgb_only / "exp.toml"
    text = TINY.format(methods="[]", run_extra="").replace("methods = []\n", "")
    cfg.write_text(text.replace('obs_keys = ["joint_pos"]\n', ""))
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--set", "eval.offline=false"]
    assert main([*run, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[run].methods (unset): bc, visual, na-fusion, collage\n" in out
    keys = next(line for line in out.splitlines() if "[policy.model].obs_keys (unset)" in line)
    assert "ee_pos, joint_pos" in keys and "has no 'state'" in keys
    trained = [line.split()[1] for line in out.splitlines() if line.startswith("train")]
    # named as chosen, the same keys are the same stages (the choice is the value)
    chosen = keys.split("(unset): ")[1].split(" (")[0].split(", ")
    assert main([*run, "--dry-run", "--set", f"policy.model.obs_keys={chosen}"]) == 0
    again = capsys.readouterr().out
    assert [line.split()[1] for line in again.splitlines() if line.startswith("train")] == trained
    assert "[policy.model].obs_keys (unset)" not in again
    # the same config with the old default written out is refused with one line
    assert main([*run, "--dry-run", "--set", "policy.model.obs_keys=['state']"]) == 2
    assert "no low-dim observation 'state'" in _one_line_error(capsys)


def test_the_offline_evaluation_says_its_cost_and_its_folds_are_bounded(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(rgb_only, '["bc", "collage"]', 'fuse = ["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]

    def plan(*sets: str) -> tuple[list[list[str]], str]:
        assert main([*run, *(a for s in sets for a in ("--set", s))]) == 0
        lines = capsys.readouterr().out.splitlines()
        cost = [line for line in lines if line.startswith("Offline evaluation")]
        return [line.split() for line in lines[2:] if not line.startswith("Offline")], "".join(cost)

    every, cost = plan()
    without, none = plan("eval.offline=false")
    assert not none  # nothing to say when it is off
    # 2 folds (target_demos = 2), each: 2 fold data, segment, embed, retrieve, reference,
    # weigh, 2 trainings, 2 scores (one per method) and the held-out demo's embeddings
    extra = len(every) - len(without)
    assert f"2 leave-one-out fold(s) per target add {extra} of the {len(every)} stages" in cost
    assert "4 trainings, 2 reference policies, 4 scores" in cost
    assert f"{len(every) / len(without):.1f}x the {len(without)} stages of the rest" in cost
    one, cost = plan("eval.offline_folds=1")
    assert "1 leave-one-out fold(s)" in cost
    # a bound moves no key: fold 0's stages are those of the unbounded plan
    assert {r[1] for r in one} < {r[1] for r in every}
    assert [r for r in one if r[-1] == "0"] == [r for r in every if r[-1] == "0"]
    assert len(every) - len(one) == extra // 2
    for bad, message in [
        ("eval.offline_folds=3", "3 is more than [data].target_demos = 2"),
        ("eval.offline_folds=0", "must be >= 1, got 0"),
    ]:
        assert main([*run, "--set", bad]) == 2
        assert message in _one_line_error(capsys)
    assert main([*run, "--set", "eval.offline_folds=1", "--set", "eval.offline=false"]) == 2
    assert "set only with the offline evaluation on" in _one_line_error(capsys)


def test_prior_episodes_too_short_to_match_are_counted_only_none_left_is_refused(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lengths = [5, 12, 7, 12]
    write_robomimic(
        rgb_only / "prior.hdf5",
        [make_episode(i, t=n, rich=False, instruction="task 0") for i, n in enumerate(lengths)],
        overwrite=True,
    )
    cfg = _config(rgb_only, '["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]
    assert main([*run, "--set", "eval.offline=false"]) == 0
    out = capsys.readouterr().out
    assert "[data].prior: 2 of 4 episodes are shorter than every target segment (12" in out
    assert "S-DTW retrieval (visual) leaves them out" in out
    write_robomimic(
        rgb_only / "prior.hdf5",
        [make_episode(i, t=5, rich=False, instruction="task 0") for i in range(2)],
        overwrite=True,
    )
    assert main([*run, "--set", "eval.offline=false"]) == 2
    assert "its longest episode has 5 frame(s)" in _one_line_error(capsys)


def test_set_and_resources_reach_the_plan(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(rgb_only, '["bc"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]
    assert main(run) == 0
    one = [line for line in capsys.readouterr().out.splitlines() if line.startswith("train")]
    assert main([*run, "--set", "resources.train.threads=2"]) == 0
    two = [line for line in capsys.readouterr().out.splitlines() if line.startswith("train")]
    assert one[0].split()[3] == "1" and two[0].split()[3] == "2"
    assert one[0].split()[1] != two[0].split()[1]  # threads are part of the key
    for bad, message in [
        ("retrieval.k=0", "[retrieval].k: must be >= 1, got 0"),
        ("retrieval", "--set retrieval: expected TABLE.KEY=VALUE"),
        ("run.seeds=[0", "is not a TOML value"),
        ("resources.evaluate.threads=2", "set by [run].workers"),
        ("policy.train.num_threads=2", "set by [resources.train].threads"),
        ("run.executor='cluster'", "unknown executor 'cluster'"),
    ]:
        assert main([*run, "--set", bad]) == 2, bad
        assert message in _one_line_error(capsys), bad


def test_encoder_defaults_and_revisions_are_part_of_the_keys(
    rgb_only: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from collage.features.visual import EfficientNetLite0Encoder as EfficientNetLite0

    cfg = _config(rgb_only, '["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]

    def embed_keys(*sets: str) -> list[str]:
        assert main([*run, *(a for s in sets for a in ("--set", s))]) == 0
        out = capsys.readouterr().out.splitlines()
        return [line.split()[1] for line in out if line.startswith("embed")]

    plain = embed_keys()
    default = EfficientNetLite0.Config().channels_last
    # Options resolve to the whole config: naming a default is the same stage ...
    assert embed_keys(f"features.visual.channels_last={str(default).lower()}") == plain
    assert embed_keys(f"features.visual.channels_last={str(not default).lower()}") != plain
    # ... and a revised encoder (its code changed its vectors) is a new stage.
    monkeypatch.setattr(EfficientNetLite0, "revision", 1)
    assert embed_keys() != plain


@pytest.mark.parametrize("text", ['{"run": {', "[]", "null"])
def test_a_damaged_config_json_in_the_run_folder_is_one_line(
    rgb_only: Path, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(rgb_only, '["bc"]')
    run = rgb_only / "run"
    run.mkdir()
    (run / "config.json").write_text(text)
    assert main(["run", str(cfg), "--run-dir", str(run), "--dry-run"]) == 2
    err = _one_line_error(capsys)
    assert f"{run}: config.json is damaged" in err and "different configuration" not in err


def test_a_dead_raylet_mid_stage_is_one_line_and_exit_1(
    rgb_only: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The translation of Ray's errors when the cluster goes (a raylet killed mid-stage
    raises LocalRayletDiedError from ray.wait): one line, exit 1, how to resume."""
    ray = pytest.importorskip("ray", reason="the ray extra is not installed")
    from types import SimpleNamespace

    from collage.experiment import executors

    class DeadCluster(executors.RayBackend):
        def __init__(self, *_: object, **__: object) -> None:
            def wait(*_: object, **__: object) -> None:
                raise ray.exceptions.LocalRayletDiedError()

            self._ray = SimpleNamespace(exceptions=ray.exceptions, wait=wait)
            self._lost = executors.ray_cluster_lost(ray)
            self.capacity = executors.Capacity(4.0, 0.0, 0.0)
            self._remote = SimpleNamespace(
                options=lambda **_: SimpleNamespace(remote=lambda task: object())
            )
            self._refs = {}
            self._where = {}

    monkeypatch.setattr("collage.experiment.runner.make_backend", lambda *a, **k: DeadCluster())
    cfg = _config(rgb_only, '["bc"]', 'executor = "ray"').read_text()
    (rgb_only / "exp.toml").write_text(cfg.replace('executor = "inline"\n', ""))
    assert (
        main(["run", str(rgb_only / "exp.toml"), "--run-dir", str(rgb_only / "run"), "--no-report"])
        == 1
    )
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and "started" in err.splitlines()[0], err  # mid-run
    assert last.startswith(
        "collage: error: the Ray cluster was lost mid-run (LocalRayletDiedError"
    ), err
    assert last.endswith("rerun the same command to resume")


def test_an_unreachable_ray_address_is_our_one_line_only(
    rgb_only: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    """Ray's own retry warnings (written by its C++ core straight to fd 2) stay out."""
    import os

    ray = pytest.importorskip("ray", reason="the ray extra is not installed")

    def unreachable(*_: object, **__: object) -> None:
        os.write(2, b"[W rpc_client.h:153] Failed to connect to GCS within 5 seconds.\n")
        raise ConnectionError("Could not find any running Ray instance")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", unreachable)
    cfg = _config(rgb_only, '["bc"]', 'ray_address = "192.0.2.1:6379"').read_text()
    (rgb_only / "exp.toml").write_text(cfg.replace('executor = "inline"', 'executor = "ray"'))
    assert (
        main(["run", str(rgb_only / "exp.toml"), "--run-dir", str(rgb_only / "run"), "--no-report"])
        == 2
    )
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "GCS" not in err, err
    assert "[run].ray_address '192.0.2.1:6379': no Ray cluster to connect to" in err


# --- checks before any work (issue 21, item 3) ------------------------------------------


def test_a_prior_of_one_frame_episodes_is_refused_before_work(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_robomimic(
        rgb_only / "prior.hdf5",
        [make_episode(i, t=1, rich=False, instruction="task 0") for i in range(4)],
        overwrite=True,
    )
    cfg = _config(rgb_only, '["visual"]')
    assert main(["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]) == 2
    err = _one_line_error(capsys)
    assert f"[data].prior[0]: {rgb_only / 'prior.hdf5'}: its longest episode has 1 frame(s)" in err
    assert "[segment].min_length = 20" in err and "retrieved.hdf5" not in err
    # The symmetric step pattern matches any episode with a frame.
    symmetric = '--set=retrieval.pattern="symmetric"'
    assert main(["run", str(cfg), "--run-dir", str(rgb_only / "run"), symmetric, "--dry-run"]) == 0


def test_a_target_of_one_frame_demos_is_warned_of(
    rgb_only: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    write_robomimic(
        rgb_only / "target.hdf5",
        [make_episode(10 + i, t=1, rich=False, instruction="task 0") for i in range(2)],
        overwrite=True,
    )
    cfg = _config(rgb_only, '["bc"]')
    with caplog.at_level(logging.WARNING):
        assert main(["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]) == 0
    assert (
        "[data].targets[0]: target.hdf5: 2 of 2 demos have fewer than 2 frames "
        "(episode 'ep10': 1)" in caplog.text
    )


def _two_cameras(path: Path, first: int, names: tuple[str, ...]) -> None:
    import dataclasses

    eps = []
    for i in range(first, first + 4):
        ep = make_episode(i, t=12, rich=False, instruction="task 0")
        cam = ep.cameras["agentview"]
        eps.append(dataclasses.replace(ep, cameras={n: cam for n in names}))
    write_robomimic(path, eps, overwrite=True)


def test_the_cameras_a_modality_averages_are_compared_before_work(
    rgb_only: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    import logging

    _two_cameras(rgb_only / "target.hdf5", 10, ("agentview", "wrist"))
    _two_cameras(rgb_only / "prior.hdf5", 0, ("agentview", "front"))
    cfg = _config(rgb_only, '["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]
    with caplog.at_level(logging.WARNING):
        assert main(run) == 0
    assert (
        "the visual modality averages different cameras in the prior and the targets "
        "(prior.hdf5: agentview, front; target.hdf5: agentview, wrist)" in caplog.text
    )
    assert main([*run, '--set=features.visual.cameras=["agentview", "wrist"]']) == 2
    err = _one_line_error(capsys)
    assert (
        f"[features.visual].cameras: {rgb_only / 'prior.hdf5'} (in [data].prior[0]): "
        "episode 'ep0' has no camera 'wrist'"
        in err
        and "(has: agentview, front)" in err
    )


def test_an_unknown_camera_is_blamed_on_the_cameras_key(
    rgb_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # It was blamed on [run].methods ("visual use(s) the visual modality, which needs
    # RGB frames"), as if the data had no RGB at all.
    cfg = _config(rgb_only, '["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]
    assert main([*run, '--set=features.visual.cameras=["nope"]']) == 2
    err = _one_line_error(capsys)
    assert "[features.visual].cameras: " in err and "no camera 'nope'" in err, err
    assert "[run].methods" not in err and "(has: agentview)" in err


def test_nan_from_a_cache_edit_a_lookup_misses_names_the_store(
    rgb_only: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The documented gap: a same-size edit of a large file with its mtime restored is not
    # re-hashed by a lookup. It surfaced as "prior embeddings: NaN ... in episode 1" with
    # no word of which store or of `collage cache verify`.
    import json
    import os

    import numpy as np

    from collage import integrity

    cfg = _config(rgb_only, '["visual"]')
    cache = rgb_only / "cache"
    common = ["--no-report", "--set", "eval.offline=false", "--set", f'run.cache="{cache}"']
    assert main(["run", str(cfg), "--run-dir", str(rgb_only / "a"), *common]) == 0
    prior_embed = next(
        p.parent
        for p in (cache / "embed").glob("*/_stage.json")
        if json.loads(p.read_text())["label"]["task"] == "prior"
    )
    vectors = next(prior_embed.rglob("vectors.npy"))
    st = vectors.stat()
    rows = np.load(vectors, mmap_mode="r+")
    rows[-1, 0] = np.nan  # the last prior episode
    rows.flush()
    del rows
    os.utime(vectors, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert vectors.stat().st_size == st.st_size
    monkeypatch.setattr(integrity, "SMALL_BYTES", 0)  # as if vectors.npy were > 4 MiB
    capsys.readouterr()
    again = ["run", str(cfg), "--run-dir", str(rgb_only / "b"), *common, "--set", "retrieval.k=1"]
    assert main(again) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "NaN or infinite values in episode 3" in err, err
    line = next(x for x in err.splitlines() if "NaN" in x)
    assert str(prior_embed) in line and f"collage cache verify {prior_embed}" in line


def _dry_rows(run: list[str], capsys: pytest.CaptureFixture[str], *sets: str) -> list[list[str]]:
    """The dry run's stage rows: kind, key, status, threads, mem, gpus, label..."""
    from collage.experiment.graph import STAGES

    assert main([*run, *(a for s in sets for a in ("--set", s))]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    return [r for r in rows if r and r[0] in STAGES]  # (not the offline evaluation's cost)


def test_a_cuda_device_that_is_not_here_stops_the_config_check(
    rgb_only: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = _config(rgb_only, '["visual"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run")]
    for extra, key in [
        ("run.device='cuda'", "[run].device"),
        ("features.visual.device='cuda:0'", "[features.visual].device"),
    ]:
        for dry in ([], ["--dry-run"]):
            assert main([*run, "--set", extra, *dry]) == 2, extra
            err = _one_line_error(capsys)
            assert f"exp.toml: {key}: '" in err and "no CUDA device is visible here" in err
    assert not (rgb_only / "run").exists()  # stopped before the run folder was made
    # An unused modality's device is not checked; a malformed one is, by the parser.
    assert main([*run, "--set", "features.shape.device='cuda'", "--dry-run"]) == 0
    capsys.readouterr()
    assert main([*run, "--set", "features.visual.device='gpu'", "--dry-run"]) == 2
    assert "[features.visual].device: string should match pattern" in _one_line_error(capsys)


def test_devices_reach_the_keys_and_the_gpus_of_the_plan(
    rgb_only: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    # The plan is only shown, never run: a CUDA device may be pretended for it.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    cfg = _config(rgb_only, '["motion", "language", "collage"]', 'fuse = ["motion", "language"]')
    run = ["run", str(cfg), "--run-dir", str(rgb_only / "run"), "--dry-run"]

    def by_stage(rows: list[list[str]]) -> dict[tuple[str, str], tuple[str, float]]:
        return {(r[0], " ".join(r[6:])): (r[1], float(r[5])) for r in rows}

    cpu = by_stage(_dry_rows(run, capsys))
    gpu = by_stage(_dry_rows(run, capsys, "run.device='cuda'"))
    assert cpu.keys() == gpu.keys()
    assert all(g == 0 for _, g in cpu.values())
    for (kind, label), (key, gpus) in gpu.items():
        on_gpu = kind in ("fit", "embed", "reference", "train", "score") or (
            kind == "retrieve" and not label.endswith("language")
        )  # S-DTW sets only
        assert gpus == (1.0 if on_gpu else 0.0), (kind, label)
        # GPU floats differ from the CPU's: every stage computed on one has its own key
        # (and so does everything downstream); data, folds and segments do not depend on it.
        moved = kind not in ("data", "fold", "segment")
        assert (key != cpu[(kind, label)][0]) == moved, (kind, label)
    # [features.<modality>].device overrides [run].device for that modality alone.
    mixed = by_stage(_dry_rows(run, capsys, "run.device='cuda'", "features.motion.device='cpu'"))
    for (kind, label), (key, gpus) in mixed.items():
        if kind in ("fit", "embed") and "motion" in label:
            assert gpus == 0 and key == cpu[(kind, label)][0], (kind, label)
        elif kind in ("fit", "embed"):
            assert gpus == 1 and key == gpu[(kind, label)][0], (kind, label)
    # [resources.<kind>].gpus still decides over the default.
    pinned = by_stage(_dry_rows(run, capsys, "run.device='cuda'", "resources.embed.gpus=0.5"))
    assert {g for (kind, _), (_, g) in pinned.items() if kind == "embed"} == {0.5}


def test_a_run_folder_from_before_a_new_setting_still_resumes() -> None:
    """A setting added by a newer collage (absent from the folder's config.json) does not
    make the configs differ; a changed or removed one does."""
    from collage.commands.experiment import _same_config

    old = {"run": {"seeds": [0]}, "retrieval": {"k": 4}}
    assert _same_config(old, {**old, "sharding": {"shard_episodes": 0}})
    assert _same_config(old, {"run": {"seeds": [0], "device": "cpu"}, "retrieval": {"k": 4}})
    assert not _same_config(old, {"run": {"seeds": [1]}, "retrieval": {"k": 4}})
    assert not _same_config({**old, "gone": 1}, old)


def test_a_state_derived_ee_pos_is_shared_when_nothing_else_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Bridge (its ee_pos the state's first entries) as prior, the Lift file (no `state`)
    as target: unset obs_keys falls back to the ee_pos both have, rather than the default
    `state` that one lacks (the issue's first run on exactly these two datasets)."""
    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    bridge, lift = shared / "bridge_rlds", shared / "robomimic_lift" / "test.hdf5"
    if not (bridge.is_dir() and lift.is_file()):
        pytest.skip(f"real data not present at {shared} (needs ../shared/data beside the checkout)")
    cfg = tmp_path / "my.toml"
    cfg.write_text(
        '[run]\nname = "kitchen"\n[data]\nsource = "files"\n'
        f'prior = ["{bridge}"]\ntargets = [{{ path = "{lift}", tasks = ["Lift"] }}]\n'
        '[segment]\nmin_length = 5\n[eval]\nenv = "none"\n'
    )
    assert main(["run", str(cfg), "--run-dir", str(tmp_path / "run"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[policy.model].obs_keys (unset): ee_pos (" in out and "has no 'state'" in out
