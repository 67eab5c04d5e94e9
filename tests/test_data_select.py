"""`[data].prior` / `[data].targets` entries select and map what a run reads: tasks,
exclude_tasks, episodes, skip_missing, cameras, camera_map; a plain path keeps its data
stage; every mistake is one line before any stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from collage.data import open_dataset, write_robomimic
from collage.data.options import ReaderOptions
from collage.errors import UserError
from collage.experiment.checks import DataChecks
from collage.experiment.config import DataEntry, parse_config
from collage.experiment.context import RunContext
from collage.experiment.stages.common import first_episodes, open_data
from test_config import _cli_errors
from test_data_robomimic import make_episode

KITCHEN = ("open", "open", "close", "close", "wipe")


def _write(path: Path, tasks: tuple[str, ...], start: int = 0) -> Path:
    """A robomimic file of one episode per task (camera "agentview", obs "joint_pos")."""
    eps = []
    for i, task in enumerate(tasks, start):
        ep = make_episode(i)
        assert ep.provenance is not None
        eps.append(
            dataclasses.replace(
                ep, instruction=task, provenance=dataclasses.replace(ep.provenance, task=task)
            )
        )
    write_robomimic(path, eps)
    return path


def _config(prior: str, targets: str, extra: str = "", demos: int = 2) -> str:
    """A run config of user files; `prior` / `targets` are TOML lines of [data]."""
    return (
        f'[run]\nmethods = ["bc"]\n[data]\nsource = "files"\ntarget_demos = {demos}\n'
        f'{targets}\n{prior}\n[policy.model]\nobs_keys = ["joint_pos"]\n'
        f'[eval]\nenv = "none"\n{extra}'
    )


def _checked(tmp_path: Path, text: str) -> RunContext:
    """The run's context after `collage run`'s checks (its opened datasets)."""
    path = tmp_path / "c.toml"
    path.write_text(text)
    ctx = RunContext(parse_config(text, str(path)))
    DataChecks(ctx, tmp_path / "run", tmp_path / "cache").validate()
    return ctx


# --- parsing -----------------------------------------------------------------------------


def test_entries_are_paths_inline_tables_or_blocks() -> None:
    inline = parse_config(
        _config(
            'prior = ["a.hdf5", { path = "b", tasks = ["x"], episodes = "0-2,7" }]',
            'targets = [{ path = "t.hdf5", cameras = [], camera_map = { wrist = "image_1" } }]',
        ),
        check_paths=False,
    )
    files = inline.data.files
    assert files is not None
    assert files.prior == (DataEntry("a.hdf5"), DataEntry("b", tasks=("x",), episodes="0-2,7"))
    assert files.targets[0].cameras == () and files.targets[0].camera_map == {"wrist": "image_1"}
    assert inline.target_tasks == ("t",)
    blocks = parse_config(
        _config(
            '[[data.prior]]\npath = "a.hdf5"\n[[data.prior]]\npath = "b"\ntasks = ["x"]\n'
            'episodes = "0-2,7"\n',
            'targets = ["t.hdf5"]',
        ),
        check_paths=False,
    )
    assert blocks.data.files is not None and blocks.data.files.prior == files.prior
    # what the reader gets: the entry's keys only; the run's camera names become the data's
    assert DataEntry("a.hdf5").reader_fields() == {}
    assert files.prior[1].reader_fields() == {"tasks": ("x",), "episodes": (0, 1, 2, 7)}
    mapped = DataEntry("t", cameras=("wrist", "top"), camera_map={"wrist": "image_1"})
    assert mapped.reader_fields() == {
        "cameras": ("image_1", "top"),
        "camera_map": (("wrist", "image_1"),),
    }
    # [data].cameras holds for every entry; an entry's camera_map translates it too
    assert DataEntry("t").reader_fields(("wrist",)) == {}
    assert DataEntry("t", camera_map={"wrist": "image_1"}).reader_fields(("wrist",))["cameras"] == (
        "image_1",
    )
    # the recorded config keeps plain paths as strings (an old run folder still matches)
    written = inline.to_dict()["data"]["files"]
    assert written["prior"] == ["a.hdf5", {"path": "b", "tasks": ["x"], "episodes": "0-2,7"}]


def test_every_entry_key_is_a_reader_option() -> None:
    """One meaning per name: the entry's keys are ReaderOptions fields, not a second list."""
    entry = {f.name for f in dataclasses.fields(DataEntry)} - {"path"}
    assert entry <= {f.name for f in dataclasses.fields(ReaderOptions)}


@pytest.mark.parametrize(
    ("prior", "message"),
    [
        (
            'prior = [{ path = "p", taks = ["x"] }]',
            r"\[data\].prior\[0\]: unknown key 'taks' \(known: path, cameras, camera_map, tasks",
        ),
        ('prior = [{ tasks = ["x"] }]', r"\[data\].prior\[0\]: missing key 'path'"),
        (
            'prior = [{ path = "p", episodes = 3 }]',
            r"\[data\].prior\[0\].episodes: expected a string, got 3",
        ),
        (
            'prior = [{ path = "p", episodes = "0-x" }]',
            r"\[data\].prior\[0\].episodes: '0-x' is not an index or a range like 0-9",
        ),
        ('prior = [{ path = "p", episodes = "5-2" }]', r"prior\[0\].episodes: '5-2' is not a"),
        ('prior = [{ path = "p", tasks = "x" }]', r"prior\[0\].tasks: expected a list"),
        ('prior = [{ path = "p", tasks = [] }]', r"prior\[0\].tasks: "),
        (
            'prior = ["p", { path = "q", tasks = ["a"], exclude_tasks = ["a"] }]',
            r"prior\[1\].exclude_tasks: 'a' is also in tasks",
        ),
        (
            'prior = [{ path = "p", skip_missing = "yes" }]',
            r"prior\[0\].skip_missing: expected true or false",
        ),
        (
            'prior = [{ path = "p", camera_map = { a = "x", b = "x" } }]',
            r"prior\[0\].camera_map: camera 'x' is listed twice",
        ),
        (
            'prior = [{ path = "p", camera_map = ["x"] }]',
            r"prior\[0\].camera_map: expected a table",
        ),
        ("prior = [5]", r"\[data\].prior\[0\]: expected a path or a table"),
    ],
)
def test_entry_mistakes_are_one_line(prior: str, message: str) -> None:
    with pytest.raises(UserError, match=message) as err:
        parse_config(_config(prior, 'targets = ["t.hdf5"]'), check_paths=False)
    assert "\n" not in str(err.value)


# --- selection on real files --------------------------------------------------------------


def test_tasks_and_exclude_tasks_share_one_file(tmp_path: Path) -> None:
    """One multi-task file: the target is its "open" episodes, the prior the others (no
    copy made, and no "inside the prior" refusal: the prior's entry selects)."""
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    ctx = _checked(
        tmp_path,
        _config(
            'prior = [{ path = "kitchen.hdf5", exclude_tasks = ["open"] }]',
            'targets = [{ path = "kitchen.hdf5", tasks = ["open"] }]',
        ),
    )
    prior, target = ctx.opened["[data].prior[0]"], ctx.opened["[data].targets[0]"]
    assert [ep.task for ep in prior] == ["close", "close", "wipe"]
    assert [ep.task for ep in target] == ["open", "open"]
    assert ctx.cfg.target_tasks == ("kitchen",)


def test_episodes_select_positions(tmp_path: Path) -> None:
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    _write(tmp_path / "target.hdf5", ("open", "open"), start=10)
    ctx = _checked(
        tmp_path,
        _config(
            'prior = [{ path = "kitchen.hdf5", episodes = "0-1,4" }]', 'targets = ["target.hdf5"]'
        ),
    )
    assert [ep.task for ep in ctx.opened["[data].prior[0]"]] == ["open", "open", "wipe"]


def test_cameras_empty_reads_none_unset_reads_all(tmp_path: Path) -> None:
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    _write(tmp_path / "target.hdf5", ("open", "open"), start=10)
    ctx = _checked(
        tmp_path,
        _config('prior = [{ path = "kitchen.hdf5", cameras = [] }]', 'targets = ["target.hdf5"]'),
    )
    assert ctx.opened["[data].prior[0]"][0].cameras == {}
    assert set(ctx.opened["[data].targets[0]"][0].cameras) == {"agentview"}


def test_camera_map_names_the_cameras_retrieval_and_the_policy_read(tmp_path: Path) -> None:
    """`front` is the run's name for the files' `agentview`: the policy and the visual
    features name it, the checks pass, and the data stage's dataset carries it."""
    from collage.experiment.runner import Runner

    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    _write(tmp_path / "target.hdf5", ("open", "open"), start=10)
    mapped = 'camera_map = { front = "agentview" }'
    text = (
        _config(
            f'prior = [{{ path = "kitchen.hdf5", {mapped} }}]',
            f'targets = [{{ path = "target.hdf5", {mapped} }}]',
            '[features.visual]\ncameras = ["front"]\n',
        )
        .replace('obs_keys = ["joint_pos"]', 'obs_keys = ["joint_pos"]\ncameras = ["front"]')
        .replace('methods = ["bc"]', 'methods = ["bc", "visual"]')
    )
    (tmp_path / "c.toml").write_text(text)
    runner = Runner(parse_config(text, str(tmp_path / "c.toml")), tmp_path / "run")
    runner.validate()
    data = [n for n in runner.plan().graph if n.kind == "data"]
    assert len(data) == 2
    for node in data:
        work = tmp_path / node.key
        work.mkdir()
        node.stage.run({}, work)
        ds = open_data(work)
        assert set(ds[0].cameras) == {"front"}
        assert ds.meta["camera_map"] == {"front": "agentview"}
        assert node.stage.params()["readers"] == [{"camera_map": [["front", "agentview"]]}]


def test_plain_paths_keep_their_data_stage(tmp_path: Path) -> None:
    """A plain path's data stage has exactly the fields it had before entries had keys,
    so its key, and every key after it, stay where they were."""
    from collage.experiment.runner import Runner

    prior = _write(tmp_path / "kitchen.hdf5", KITCHEN)
    target = _write(tmp_path / "target.hdf5", ("open", "open"), start=10)
    text = _config('prior = ["kitchen.hdf5"]', 'targets = ["target.hdf5"]')
    (tmp_path / "c.toml").write_text(text)
    runner = Runner(parse_config(text, str(tmp_path / "c.toml")), tmp_path / "run")
    runner.validate()
    params = [n.stage.params() for n in runner.plan().graph if n.kind == "data"]
    assert params == [
        {
            "paths": [str(prior.resolve())],
            "reader": {},
            "first": 0,
            "fingerprint": open_dataset(prior).fingerprint,
        },
        {
            "paths": [str(target.resolve())],
            "reader": {},
            "first": 2,
            "fingerprint": first_episodes(open_dataset(target), 2).fingerprint,
        },
    ]


# --- mistakes found before any stage ------------------------------------------------------


def test_copy_check_names_the_key_that_removes_the_copies(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    _write(tmp_path / "target.hdf5", ("open", "open"))  # the kitchen's first two, again
    err = _cli_errors(
        tmp_path, _config('prior = ["kitchen.hdf5"]', 'targets = ["target.hdf5"]'), capsys
    )
    assert "[data].prior[0]" in err and "is a copy of the target demonstration" in err
    assert "(2 copies in all)" in err
    assert 'exclude_tasks = ["open"]' in err and 'episodes = "2-4"' in err
    # the key it names does remove them
    _checked(
        tmp_path,
        _config(
            'prior = [{ path = "kitchen.hdf5", exclude_tasks = ["open"] }]',
            'targets = ["target.hdf5"]',
        ),
    )
    _checked(
        tmp_path,
        _config(
            'prior = [{ path = "kitchen.hdf5", episodes = "2-4" }]', 'targets = ["target.hdf5"]'
        ),
    )


def test_the_same_file_unselected_is_still_inside_the_prior(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    err = _cli_errors(
        tmp_path,
        _config(
            'prior = ["kitchen.hdf5"]', 'targets = [{ path = "kitchen.hdf5", tasks = ["open"] }]'
        ),
        capsys,
    )
    assert "[data].targets[0]" in err and "inside the prior" in err and "exclude_tasks" in err


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ('tasks = ["opne"]', "task(s) 'opne' not in the data (it has 3: 'close', 'open', 'wipe')"),
        ('exclude_tasks = ["wipe", "opne"]', "task(s) 'opne' not in the data"),
        ('tasks = ["open"], exclude_tasks = ["close"]', None),
        ('episodes = "0-9"', "episode(s) 5-9 not in the data (it has 0-4)"),
        ('cameras = ["wrist"]', "camera(s) wrist not found (cameras: agentview)"),
        (
            'camera_map = { wrist = "image_1" }',
            "camera_map: wrist = 'image_1': the data has no camera 'image_1' (cameras: agentview)",
        ),
        ('tasks = ["open"], episodes = "2-4"', "the episodes and tasks selected leave no episode"),
    ],
)
def test_what_the_data_lacks_is_one_line_before_any_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], entry: str, message: str | None
) -> None:
    _write(tmp_path / "kitchen.hdf5", KITCHEN)
    _write(tmp_path / "target.hdf5", ("open", "open"), start=10)
    text = _config(f'prior = [{{ path = "kitchen.hdf5", {entry} }}]', 'targets = ["target.hdf5"]')
    if message is None:  # a selection that leaves episodes: no error
        assert len(_checked(tmp_path, text).opened["[data].prior[0]"]) == 2
        return
    err = _cli_errors(tmp_path, text, capsys)
    assert "bad.toml: [data].prior[0]: " in err and message in err


# --- the reader options themselves ---------------------------------------------------------


def test_open_dataset_renames_cameras_everywhere(tmp_path: Path) -> None:
    from collage.data.lazy import episode_infos

    path = _write(tmp_path / "kitchen.hdf5", KITCHEN)
    ds = open_dataset(path, camera_map=(("front", "agentview"),), exclude_tasks=("open",))
    assert len(ds) == 3 and set(ds[0].cameras) == {"front"}
    assert [set(info.cameras) for info in episode_infos(ds)] == [{"front"}] * 3
    assert len(ds.meta["index"].records) == 3  # the reader's records stay reachable
    # the same options through JSON (a data stage's dataset.json) and a dict
    again = ReaderOptions(**ReaderOptions(camera_map={"front": "agentview"}).overrides())
    assert again.camera_map == (("front", "agentview"),)
    # a new name another camera of the data has would merge two views
    taken = ReaderOptions(camera_map=(("x", "agentview"),))
    with pytest.raises(UserError, match="camera_map: x = 'agentview': the data already has"):
        taken.missing_cameras(["agentview", "x"], "w")
    ReaderOptions(camera_map=(("x", "agentview"),), cameras=("agentview",)).missing_cameras(
        ["agentview", "x"], "w"
    )  # unless that camera is not read


def test_open_dataset_takes_episodes_as_convert_does() -> None:
    lift = Path(__file__).resolve().parents[2] / "shared/data/robomimic_lift/test.hdf5"
    if not lift.is_file():
        pytest.skip(f"{lift} not present")
    every = open_dataset(lift)
    chosen = open_dataset(lift, episodes="0-1,3")
    assert len(chosen) == 3
    assert [ep.actions.tolist() for ep in chosen] == [every[i].actions.tolist() for i in (0, 1, 3)]
