"""The whole pipeline on a tiny Meta-World configuration, with the real stages.

2 prior tasks, 1 target task, 32x32 images, tiny encoders and policies, a few training
steps and rollouts. Checks: every method is trained and evaluated; weights, retrieved-set
make-up and previews reach the report; a rerun reuses everything; a changed parameter
reruns only what depends on it; a run killed mid-stage resumes to the same results.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from collage.experiment.config import parse_config
from collage.experiment.executors import Event
from collage.experiment.report import write_report
from collage.experiment.results import RunResults
from collage.experiment.runner import Runner
from collage.experiment.stages.data import Fold

if importlib.util.find_spec("metaworld") is None:
    pytest.skip("Meta-World is an optional extra ('.[sim]')", allow_module_level=True)

from collage.envs.metaworld import gl, rendering_available

# Generation and rollouts run in this process (workers = 0): pick a GL backend that
# renders before anything imports mujoco, or skip when this machine cannot render.
RENDER_OK, RENDER_REASON = rendering_available()
BACKEND = gl.configure_process(render=True) if RENDER_OK else ""
pytestmark = pytest.mark.skipif(
    not RENDER_OK or BACKEND not in gl.RENDER_BACKENDS,
    reason=f"no headless OpenGL for MuJoCo here ({RENDER_REASON or BACKEND})",
)

TINY = """
[run]
name = "tiny"
methods = {methods}
seeds = [0]
workers = 0
cache = "{cache}"
executor = "inline"

[data]
source = "metaworld"
prior_tasks = ["door-open", "drawer-close"]
target_tasks = ["door-lock"]
prior_demos = 2
target_demos = 2
image_size = 32

[features.motion]
size = 32
epochs = 1
max_train_frames = 128
width = 8
token_dim = 32
latent_dim = 16
layers = 1
heads = 2

[features.shape]
epochs = 1
max_train_frames = 64
num_points = 128
sa1 = [32, 0.2, 8]
sa2 = [8, 0.4, 8]
embed_dim = 32
decoder_points = 64

[retrieval]
k = 4

[weighting]
epochs = 2

[policy]
profile = "cpu"

[policy.model]
embed_dim = 32
num_heads = 2
num_layers = 1
lowdim_hidden = 32

[policy.train]
steps = {steps}
batch_size = 8
checkpoint_every = 5

[eval]
episodes = {episodes}
max_steps = 40
"""


ALL = ("bc", "visual", "na-fusion", "collage")


def _config(
    cache: Path, *, steps: int = 20, episodes: int = 2, methods: tuple[str, ...] = ALL
) -> str:
    return TINY.format(
        cache=cache, steps=steps, episodes=episodes, methods=json.dumps(list(methods))
    )


def _run(text: str, run_dir: Path) -> tuple[RunResults, list[Event]]:
    events: list[Event] = []
    cfg = parse_config(text, "tiny.toml")
    runner = Runner(cfg, run_dir, progress=events.append)
    runner.validate()
    return runner.run(), events


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RunResults, list[Event]]:
    root = tmp_path_factory.mktemp("pipeline")
    results, events = _run(_config(root / "cache"), root / "run")
    return root, results, events


def test_every_method_trained_evaluated_and_reported(
    first: tuple[Path, RunResults, list[Event]],
) -> None:
    root, results, events = first
    assert {e.node.kind for e in events if e.status == "done"} >= {
        "generate",
        "fit",
        "embed",
        "segment",
        "retrieve",
        "reference",
        "weigh",
        "train",
        "evaluate",
        "preview",
    }
    # Event names stage, task, method and seed.
    trains = [e.node.label for e in events if e.node.kind == "train" and e.status == "start"]
    assert {(e.task, e.method, e.seed) for e in trains} == {
        ("door-lock", m, 0) for m in ("bc", "visual", "na-fusion", "collage")
    }
    assert sorted(r.method for r in results.evaluations) == sorted(results.methods)
    assert all(0.0 <= r.success_rate <= 1.0 and r.episodes == 2 for r in results.evaluations)
    (w,) = results.weights
    assert set(w.weights) == {"visual", "motion", "shape", "language"}
    assert sum(w.weights.values()) == pytest.approx(1.0)
    sets = {c.retrieval: c for c in results.compositions}
    assert set(sets) == {"visual", "motion", "shape", "language"}
    assert all(set(c.counts) <= {"door-open", "drawer-close"} for c in sets.values())
    assert sum(sets["visual"].counts.values()) >= 1
    # Language's budget is the number of frames the visual modality retrieved.
    assert sets["language"].frames <= sets["visual"].frames
    md, html = write_report(root / "run")
    text = md.read_text()
    for label in ("BC", "Visual", "NA-Fusion", "COLLAGE"):
        assert f"| {label} |" in text
    from collage.experiment.results import load_previews

    # weights, make-up, and a matches figure per target segment
    (preview,) = results.previews.values()
    segments = load_previews(root / "run" / preview)
    assert [p.segment for p in segments] == list(range(len(segments)))
    assert html.read_text().count("data:image/png;base64,") == 2 + len(segments)


def test_every_final_policy_is_at_a_name_with_what_it_came_from(
    first: tuple[Path, RunResults, list[Event]],
) -> None:
    from collage.errors import UserError
    from collage.policy.catalog import RunOutputs
    from collage.policy.rollout import load_policy

    root, results, _ = first
    run = root / "run"
    outputs = RunOutputs.load(run)
    assert sorted(p.method for p in outputs.policies) == sorted(ALL)
    for p in outputs.policies:
        folder = run / p.checkpoint
        assert p.checkpoint == f"policies/door-lock/{p.method}-seed0"
        assert sorted(f.name for f in folder.iterdir()) == ["model.safetensors", "policy.json"]
        stage_files = Path(p.stage) / "policy"
        # hard links: the same file as the train stage's, no bytes copied
        assert p.link == "hardlink"
        assert os.path.samefile(folder / "policy.json", stage_files / "policy.json")
        evals = [e for e in results.evaluations if e.method == p.method]
        assert p.rollouts is not None and p.rollouts["episodes"] == evals[0].episodes
        lo, hi = p.rollouts["interval_95"]
        assert lo <= p.rollouts["success_rate"] <= hi
    collage = outputs.select(method="collage")
    assert collage.mixing == "weighted"
    assert {s.name for s in collage.sets} == {"visual", "motion", "shape", "language"}
    assert all(Path(s.retrieved).is_file() and Path(s.matches).is_file() for s in collage.sets)
    # each set names the prior it was retrieved from (the export reads its frames there)
    assert all(
        Path(s.prior).is_dir() and Path(s.prior).parent.name in ("generate", "data")
        for s in collage.sets
    )
    assert collage.weights == results.weights[0].weights
    assert outputs.select(method="bc").sets == () and outputs.select(method="bc").weights is None
    # load_policy takes the experiment's run folder, choosing by task/method/seed
    policy = load_policy(run, task="door-lock", method="collage", seed=0)
    assert policy.path == (run / collage.checkpoint).resolve()
    with pytest.raises(UserError, match=r"4 policies match; choose with --method \(has: "):
        load_policy(run)
    with pytest.raises(UserError, match="no policy for method=strap; it has: door-lock/bc-seed0"):
        load_policy(run, method="strap")
    md = run / "report" / "report.md"
    write_report(run)
    assert "## Policies" in md.read_text() and "policies/door-lock/collage-seed0" in md.read_text()


def test_a_run_folder_serves_and_exports_by_task_and_method(
    first: tuple[Path, RunResults, list[Event]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import numpy as np

    from collage.cli import main
    from collage.export import read_export
    from collage.policy.catalog import RunOutputs
    from collage.policy.rollout import load_policy
    from collage.serve.client import PolicyClient
    from collage.serve.server import PolicyServer, RunningServer

    root, _, _ = first
    run = root / "run"
    # the served policy answers what the run's own policy answers in-process
    policy = load_policy(run, method="collage")
    target = next(iter((root / "cache" / "generate").glob("*/door-lock.hdf5")))
    from collage.data import open_dataset

    ep = open_dataset(target)[0]
    keys = policy.spec.model.obs_keys
    obs = {k: (ep.ee_pos[0] if k == "ee_pos" else ep.low_dim[k][0]) for k in keys}
    obs |= {f"image/{c}": np.asarray(ep.cameras[c].rgb[0]) for c in policy.cameras}
    expected = policy([obs], ep.instruction)
    with (
        RunningServer(
            PolicyServer(load_policy(run, method="collage"), port=0), timeout=60
        ) as running,
        PolicyClient("127.0.0.1", running.info.port, timeout=60) as client,
    ):
        assert client.metadata["observation"] == policy.interface["observation"]
        got = client.infer({**obs, "prompt": ep.instruction, "reset": True})["actions"]
    np.testing.assert_array_equal(got, expected)
    # export the weighted mixture COLLAGE trained on, in both formats
    entry = RunOutputs.load(run).select(method="collage")
    for fmt in ("robomimic", "lerobot"):
        out = tmp_path / fmt
        assert (
            main(["export", str(run), str(out), "--method", "collage", "--format", fmt, "-q"]) == 0
        )
        exported = read_export(out)
        if fmt == "robomimic":  # retrieved windows exported with every camera of the prior
            from collage.retrieval.materialize import is_lean

            mixed = open_dataset(out / "mixture.hdf5")
            shapes = {c: v.rgb.shape[1:] for c, v in mixed[0].cameras.items()}
            assert shapes and not any(is_lean(e) for e in mixed)
            assert all({c: v.rgb.shape[1:] for c, v in e.cameras.items()} == shapes for e in mixed)
        shares: dict[str, float] = {}
        anchors: dict[str, int] = {}
        for rec, w in zip(exported.episodes, exported.episode_weights, strict=True):
            shares[rec["modality"]] = shares.get(rec["modality"], 0.0) + w
            anchors[rec["modality"]] = (
                anchors.get(rec["modality"], 0) + rec["anchor_end"] - rec["anchor_start"]
            )
        # COLLAGE's sampling: set f with w_f, then uniform over set_f ∪ D_target
        assert entry.weights is not None
        assert set(shares) == {"target", *entry.weights}
        n_t = anchors["target"]
        for name, w in entry.weights.items():
            assert shares[name] == pytest.approx(w * anchors[name] / (anchors[name] + n_t))
        assert shares["target"] == pytest.approx(
            sum(w * n_t / (anchors[f] + n_t) for f, w in entry.weights.items())
        )
    capsys.readouterr()
    assert (
        main(
            [
                "export",
                str(run),
                str(tmp_path / "robomimic"),
                "--method",
                "collage",
                "--format",
                "robomimic",
            ]
        )
        == 2
    )  # never overwritten
    assert "already exists" in capsys.readouterr().err


def test_rerun_reuses_every_stage(first: tuple[Path, RunResults, list[Event]]) -> None:
    root, results, _ = first
    again, events = _run(_config(root / "cache"), root / "run2")
    assert events and all(e.status == "cached" for e in events)
    assert again.evaluations == results.evaluations
    assert again.weights == results.weights


def test_changed_parameter_reruns_only_dependents(
    first: tuple[Path, RunResults, list[Event]],
) -> None:
    root, _, _ = first
    _, events = _run(_config(root / "cache", episodes=1), root / "run3")
    computed = {e.node.kind for e in events if e.status == "done"}
    assert computed == {"evaluate"}


def _checkpoint_written(cache: Path) -> bool:
    return any((cache / "train").glob(".*.work/policy/checkpoints/step_*.pt"))


def test_kill_mid_stage_then_resume_gives_the_same_results(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    root, results, _ = first
    # Reuse the upstream stages; training and evaluation start afresh and get killed.
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache", cache, ignore=shutil.ignore_patterns("train", "evaluate"))
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(_config(cache, methods=("collage",)))
    cmd = [
        sys.executable,
        "-m",
        "collage.cli",
        "run",
        str(cfg),
        "--run-dir",
        str(tmp_path / "run"),
        "--no-report",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not _checkpoint_written(cache) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.kill(proc.pid, signal.SIGKILL)  # mid-stage: training has checkpoints, no policy yet
    proc.wait()
    assert not list(cache.glob("train/*/_stage.json"))
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    resumed = RunResults.load(tmp_path / "run")
    (record,) = [json.loads(p.read_text()) for p in cache.glob("train/*/_stage.json")]
    assert record["resumed"] is True  # the killed stage resumed, it did not restart
    # Same stage key, same result as the uninterrupted run: weights and success rate.
    key = record["key"]
    assert _state(cache / "train" / key) == _state(root / "cache" / "train" / key)
    assert resumed.evaluations == [r for r in results.evaluations if r.method == "collage"]


def _state(stage_dir: Path) -> dict[str, bytes]:
    from collage.policy.checkpoint import load_checkpoint

    ckpt = load_checkpoint(stage_dir / "policy")
    return {k: v.numpy().tobytes() for k, v in ckpt.model.items()}


def test_own_files_as_prior_and_target_without_a_simulator(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    root, _, _ = first
    data = root / "cache" / "generate"
    prior = next(p.parent for p in data.glob("*/door-open.hdf5"))
    target = next(data.glob("*/door-lock.hdf5"))
    text = _config(tmp_path / "cache", methods=("bc",))
    text = text.replace(
        text[text.index("[data]") : text.index("[features.motion]")],
        f'[data]\nsource = "files"\nprior = ["{prior}"]\ntargets = ["{target}"]\n'
        "target_demos = 2\n\n",
    )
    results, events = _run(text.replace("[eval]\n", '[eval]\nenv = "none"\n'), tmp_path / "r")
    assert results.tasks == ["door-lock"] and results.evaluations == []
    trained = [e.node.label for e in events if e.node.kind == "train" and e.status == "done"]
    # The final policy, and (offline evaluation: on without a simulator) one per fold.
    assert sorted(lab.task for lab in trained) == [
        "door-lock",
        "door-lock (fold 0)",
        "door-lock (fold 1)",
    ]
    assert list((tmp_path / "cache" / "train").glob("*/policy/policy.json"))
    assert sorted((r.method, r.fold) for r in results.offline) == [("bc", 0), ("bc", 1)]
    md, _ = write_report(tmp_path / "r")
    text = md.read_text()
    assert "No evaluations in this run." in text
    assert "## Offline evaluation (held-out target demonstrations)" in text


def _outcome(cache: Path) -> dict[str, object]:
    """What a run computed, by stage key: matches, weights, policy weights, success."""
    from collage.policy.checkpoint import load_checkpoint
    from collage.retrieval import read_matches

    out: dict[str, object] = {}
    for folder in sorted((cache / "retrieve").glob("[!.]*")):
        out[f"retrieve/{folder.name}"] = read_matches(folder / "matches.parquet")
    for folder in sorted((cache / "weigh").glob("[!.]*")):
        out[f"weigh/{folder.name}"] = json.loads((folder / "weights.json").read_text())
    for folder in sorted((cache / "train").glob("[!.]*")):
        ckpt = load_checkpoint(folder / "policy")
        out[f"train/{folder.name}"] = {k: v.numpy().tobytes() for k, v in ckpt.model.items()}
    for folder in sorted((cache / "evaluate").glob("[!.]*")):
        out[f"evaluate/{folder.name}"] = json.loads((folder / "eval.json").read_text())
    return out


def _same_outcome(cache: Path, reference: Path) -> None:
    """Every stage output of `cache` equals the one with the same key in `reference` (a
    cache other tests may have added to)."""
    got, ref = _outcome(cache), _outcome(reference)
    assert got and set(got) <= set(ref)
    for key, value in got.items():
        assert value == ref[key], key


def _with_executor(text: str, executor: str) -> str:
    return text.replace('executor = "inline"', f'executor = "{executor}"\ncpus = 2')


def test_local_executor_gives_identical_results(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    root, results, _ = first
    local, events = _run(_with_executor(_config(tmp_path / "cache"), "local"), tmp_path / "run")
    assert local.evaluations == results.evaluations and local.weights == results.weights
    _same_outcome(tmp_path / "cache", root / "cache")
    # at some point two stages ran at once on the two cpus
    assert max(len(e.running) for e in events) == 2


def test_ray_executor_gives_identical_results(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    ray = pytest.importorskip(
        "ray",
        reason="the ray extra is not installed (pip install -e '.[ray]'; make test installs it)",
    )
    root, results, _ = first
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        got, _ = _run(_with_executor(_config(tmp_path / "cache"), "ray"), tmp_path / "run")
    finally:
        ray.shutdown()
    assert got.evaluations == results.evaluations and got.weights == results.weights
    _same_outcome(tmp_path / "cache", root / "cache")


def test_policies_reading_frozen_visual_features(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    """The policy's image token from the visual store: the graph gives train and reference
    stages the visual modality's own embed stages (shared, not recomputed), and rollouts
    embed live frames with the same encoder."""
    root, _, _ = first
    text = _config(root / "cache", methods=("bc", "collage")).replace(
        "[policy.model]\n",
        '[policy.model]\nobs_keys = ["ee_pos", "gripper"]\n'
        'visual_features = "efficientnet-lite0"\n',
    )
    results, events = _run(text, tmp_path / "run")
    done = {e.node.kind for e in events if e.status == "done"}
    # embeddings were reused; the retrieved sets are made again because they now hold the
    # camera frames this policy reads (the first run's sets stored none: a state policy)
    assert done == {"retrieve", "preview", "reference", "weigh", "train", "evaluate"}
    assert len(results.evaluations) == 2 and len(results.weights) == 1
    from collage.policy.checkpoint import load_checkpoint

    policies = [
        load_checkpoint(p.parent) for p in (root / "cache" / "train").glob("*/policy/policy.json")
    ]
    visual = [p.policy["visual"] for p in policies if p.policy.get("visual")]
    assert len(visual) == 2 and {v["encoder"] for v in visual} == {"efficientnet-lite0"}


def test_learning_curve_points_are_snapshots_of_one_training(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    root, _, _ = first
    text = _config(root / "cache", methods=("bc",)).replace(
        "[eval]\n", "[eval]\nat_steps = [5, 20]\ncurve_episodes = 1\n"
    )
    results, events = _run(text, tmp_path / "run")
    done = [e.node for e in events if e.status == "done"]
    # One training (a new key: it keeps a snapshot), the final rollouts and one more point.
    assert sorted(n.kind for n in done) == ["evaluate", "evaluate", "train"]
    (train,) = [n for n in done if n.kind == "train"]
    assert train.stage.snapshots == (5,)
    (final,) = results.evaluations
    (point,) = results.curve
    assert (final.step, final.episodes) == (20, 2)
    assert (point.step, point.episodes, point.method) == (5, 1, "bc")
    # Adding rollouts to a point costs only its rollouts.
    more = text.replace("curve_episodes = 1", "curve_episodes = 2")
    _, events = _run(more, tmp_path / "run2")
    assert {e.node.kind for e in events if e.status == "done"} == {"evaluate"}


def test_a_sharded_prior_embedding_is_the_unsharded_one(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    """[features].shard_episodes: one embed stage per episode range and per per-frame
    modality, joined into the unsharded store's bytes, and retrieval finds the same
    matches in it."""
    from collage.experiment.stages.common import EMBED_INFO
    from collage.retrieval import read_matches

    root, _, _ = first
    cache = root / "cache"
    text = _config(cache, methods=("na-fusion",)).replace(
        "[features.motion]\n", "[features]\nshard_episodes = 1\n\n[features.motion]\n"
    )
    text = text.replace("[eval]\n", '[eval]\nenv = "none"\noffline = false\n')
    _, events = _run(text, tmp_path / "run")
    done = [e.node for e in events if e.status == "done"]
    parts = [n for n in done if n.kind == "embed" and n.stage.episodes is not None]
    joins = [n for n in done if n.kind == "join"]
    # 4 prior episodes, 3 per-frame modalities (language stays one stage, per episode).
    assert len(parts) == 12 and sorted(n.stage.modality for n in joins) == [
        "motion",
        "shape",
        "visual",
    ]
    assert {n.stage.episodes for n in parts} == {(0, 1), (1, 2), (2, 3), (3, 4)}
    graph = Runner(parse_config(_config(cache), "t.toml"), tmp_path / "r0").plan().graph
    unsharded = {(n.kind, n.label.task, n.label.detail): n.key for n in graph}

    def store(kind: str, key: str) -> Path:
        stage_dir = cache / kind / key
        return stage_dir / json.loads((stage_dir / EMBED_INFO).read_text())["folder"]

    for join in joins:
        ref = store("embed", unsharded[("embed", "prior", join.stage.modality)])
        got = store("join", join.key)
        assert (got / "vectors.npy").read_bytes() == (ref / "vectors.npy").read_bytes()
        assert (got / "meta.json").read_bytes() == (ref / "meta.json").read_bytes()
    retrieved = [n for n in done if n.kind == "retrieve"]
    # Every set's key moved with its input's (language's with the visual set, its budget);
    # its matches did not.
    assert len(retrieved) == 4
    for node in retrieved:
        ref_key = unsharded[("retrieve", node.label.task, node.label.detail)]
        assert ref_key != node.key
        assert read_matches(cache / "retrieve" / node.key / "matches.parquet") == read_matches(
            cache / "retrieve" / ref_key / "matches.parquet"
        )


def test_the_pruning_projection_is_one_stage_per_prior_store(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    """[retrieval].prune_dims: the prior's projection is built once per S-DTW store (a
    stage every target and set of that store reads), and pruning changes no match."""
    from collage.retrieval import read_matches

    root, _, _ = first
    cache = root / "cache"
    text = _config(cache, methods=("visual", "visual-k400")).replace(
        "[retrieval]\nk = 4\n", "[retrieval]\nk = 4\nprune_dims = 8\n"
    )
    text = text.replace("[eval]\n", '[eval]\nenv = "none"\noffline = false\n')
    cfg = parse_config(text, "t.toml")
    graph = Runner(cfg, tmp_path / "r").plan().graph
    projections = [n for n in graph if n.kind == "project"]
    assert [(n.stage.dims, n.label.detail) for n in projections] == [(8, "visual projection")]
    retrieved = [n for n in graph if n.kind == "retrieve"]
    assert len(retrieved) == 2 and all(n.input("projection") is projections[0] for n in retrieved)
    _run(text, tmp_path / "run")
    plain_text = text.replace("prune_dims = 8\n", "")
    _run(plain_text, tmp_path / "run0")
    plain = Runner(parse_config(plain_text, "t.toml"), tmp_path / "r0").plan().graph
    assert not any(n.kind == "project" for n in plain)
    unpruned = {n.label.detail: n.key for n in plain if n.kind == "retrieve"}
    for node in retrieved:
        assert read_matches(cache / "retrieve" / node.key / "matches.parquet") == read_matches(
            cache / "retrieve" / unpruned[node.label.detail] / "matches.parquet"
        )


def test_until_runs_only_what_the_weights_need(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    """`collage run --until weigh`: the retrieved sets and weights, no training; the
    results hold them, and the whole run afterwards reuses them."""
    root, _, _ = first
    text = _config(root / "cache", methods=("collage",)).replace(
        "[weighting]\nepochs = 2\n", "[weighting]\nepochs = 3\n"
    )
    cfg = parse_config(text, "tiny.toml")
    events: list[Event] = []
    runner = Runner(cfg, tmp_path / "run", progress=events.append)
    runner.validate()
    results = runner.run(runner.plan().until("weigh"))
    done = {e.node.kind for e in events if e.status == "done"}
    assert done == {"reference", "weigh"}  # retrieval was cached; nothing trained
    assert len(results.weights) == 1 and not results.evaluations
    assert {c.retrieval for c in results.compositions} >= {"visual", "motion", "shape"}
    _, events = _run(text, tmp_path / "run")
    assert {e.node.kind for e in events if e.status == "done"} == {"train", "evaluate"}
    from collage.errors import UserError

    with pytest.raises(UserError, match="has no score stage"):
        runner.plan().until("score")


def test_positive_control_retrieves_the_targets_own_task(tmp_path: Path) -> None:
    text = _config(tmp_path / "cache", methods=("visual",)).replace(
        "target_demos = 2\n", "target_demos = 2\ncontrol_demos = 3\n"
    )
    results, events = _run(text, tmp_path / "run")
    kinds = [e.node.kind for e in events if e.status == "done"]
    assert kinds.count("generate") == 3 and "combine" in kinds
    # The control's door-lock demos are in the prior: each segment's best visual match
    # is one of them (at 32² with 2 prior tasks the runner-up may be door-open).
    import pyarrow.parquet as pq

    (retrieved,) = [
        e.output.path for e in events if e.node.kind == "retrieve" and e.output is not None
    ]
    matches = pq.read_table(retrieved / "matches.parquet").to_pylist()
    best = [m["episode_key"] for m in matches if m["rank"] == 0]
    assert best and all("door-lock/" in k for k in best), best
    assert any("Positive control" in n for n in results.notes)
    # The control's demonstrations are not D_target's: none of their actions are equal.
    from collage.data.checks import actions_digest
    from collage.experiment.stages.common import open_data

    folders = {
        e.node.stage.name: e.output.path
        for e in events
        if e.node.kind == "generate" and e.output is not None
    }
    target = {actions_digest(ep) for ep in open_data(folders["door-lock"])}
    control = {actions_digest(ep) for ep in open_data(folders["control"])}
    assert len(control) == 3 and not target & control


def test_a_control_from_the_targets_seed_is_refused() -> None:
    from collage.errors import UserError

    text = _config(Path("/tmp/unused"), methods=("visual",)).replace(
        "target_demos = 2\n", "target_demos = 2\ncontrol_demos = 3\ncontrol_seed = 0\n"
    )
    with pytest.raises(UserError, match="control_seed: 0 is the targets' seed"):
        parse_config(text, "tiny.toml")


def _digests(run_dir: Path) -> dict[str, str]:
    """sha256 of every file a run wrote, by its path in the run folder, without what may
    differ between identical runs: stage records (timings, pids), checksums.json (it
    carries mtimes), the report, and results.json (timings)."""
    import hashlib

    skip = {"_stage.json", "checksums.json", "results.json", "config.toml"}
    out = {}
    for p in sorted(run_dir.rglob("*")):
        rel = p.relative_to(run_dir)
        if p.is_file() and p.name not in skip and "report" not in rel.parts:
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_same_inputs_give_the_same_bytes_in_another_run_folder(tmp_path: Path) -> None:
    runs = []
    for name in ("a", "b/deeper"):
        run_dir = tmp_path / name
        text = _config(run_dir / "cache", methods=("bc", "visual", "motion", "random"), episodes=1)
        results, _ = _run(text, run_dir)
        runs.append((run_dir, results))
    (a, res_a), (b, res_b) = runs
    da, db = _digests(a), _digests(b)
    assert len(da) > 20 and da.keys() == db.keys()
    differ = sorted(k for k in da if da[k] != db[k])
    assert not differ, differ
    assert res_a.evaluations == res_b.evaluations
    # No stage output names the cache or an attempt folder.
    for p in (a / "cache").rglob("*.json"):
        if p.name not in ("_stage.json", "checksums.json"):
            assert str(a) not in p.read_text(), p


def _ancestors_avoiding(node, target_key: str, stop_kind: str) -> bool:  # type: ignore[no-untyped-def]
    """Whether every path from `node` up to the node `target_key` passes a `stop_kind`."""
    if node.key == target_key:
        return False
    if node.kind == stop_kind:
        return True
    return all(_ancestors_avoiding(dep, target_key, stop_kind) for _, dep in node.inputs)


def test_offline_folds_never_see_their_held_out_demo(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    root, _, _ = first
    text = _config(root / "cache", methods=("bc", "visual", "collage")).replace(
        "[eval]\n", "[eval]\noffline = true\n"
    )
    cfg = parse_config(text, "tiny.toml")
    runner = Runner(cfg, tmp_path / "plan")
    plan = runner.plan()
    assert len(plan.offline) == 3 * 2  # methods × folds (one seed)
    (target,) = [n for n in plan.graph if n.kind == "generate" and n.stage.name == "door-lock"]
    for (_, method, _, fold), score in plan.offline.items():
        policy, held = score.input("policy"), score.input("held_out")
        assert held.stage.fold == fold and held.stage.held_out
        # Segments, retrieval, weights and training reach the target only through the
        # fold's own selection of the other demonstrations.
        assert _ancestors_avoiding(policy, target.key, "fold"), method
        folds = [n for n in _all_ancestors(policy) if n.kind == "fold"]
        assert folds and all(n.stage == Fold(fold, held_out=False) for n in folds)
    # The final (not offline) trainings are unchanged by adding offline evaluation.
    base = Runner(
        parse_config(_config(root / "cache", methods=("bc", "visual", "collage")), "tiny.toml"),
        tmp_path / "base",
    ).plan()
    assert {k: n.key for k, n in base.train.items()} == {k: n.key for k, n in plan.train.items()}


def _all_ancestors(node):  # type: ignore[no-untyped-def]
    seen, todo = {}, [node]
    while todo:
        n = todo.pop()
        for _, dep in n.inputs:
            if dep.key not in seen:
                seen[dep.key] = dep
                todo.append(dep)
    return list(seen.values())


def test_offline_scores_each_fold_on_its_held_out_demo(
    first: tuple[Path, RunResults, list[Event]], tmp_path: Path
) -> None:
    import math

    root, _, _ = first
    text = _config(root / "cache", methods=("bc", "visual")).replace(
        "[eval]\n", '[eval]\nenv = "none"\n'
    )
    results, events = _run(text, tmp_path / "run")
    assert not results.evaluations
    records = sorted(results.offline, key=lambda r: (r.method, r.fold))
    assert [(r.method, r.fold) for r in records] == [
        ("bc", 0),
        ("bc", 1),
        ("visual", 0),
        ("visual", 1),
    ]
    for r in records:
        assert r.anchors > 20
        assert all(math.isfinite(v) for v in (r.log_likelihood, r.log_likelihood_chunk))
        assert r.mse >= 0 and r.mse_chunk >= 0
    # Different held-out demos (different lengths or actions) give different scores.
    assert records[0] != records[1]
    held = [
        e.output.path
        for e in events
        if e.node.kind == "fold" and e.node.stage.held_out and e.output is not None
    ]
    from collage.experiment.stages.common import open_data

    keys = sorted(ep.key for folder in held for ep in open_data(folder))
    assert len(keys) == 2 and keys[0] != keys[1]
