"""The stage graph, the stage store and the executors, on small test stages.

Keys are derived from every parameter; the store keeps one complete result when attempts
race, resumes an attempt whose owner died, leaves other machines' attempts alone and
rebuilds damaged entries; the local executor packs stages by their threads, runs them in
parallel, and retries a stage whose worker was killed, with an identical result.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from collage.errors import UserError
from collage.experiment import store as store_mod
from collage.experiment.executors import (
    Capacity,
    InlineBackend,
    LocalBackend,
    StageFailed,
    execute,
    run_graph,
    task_of,
)
from collage.experiment.graph import Graph, Label, Node, Resources
from collage.experiment.store import OWNER, StageStore
from graph_stages import Add, Fail, Parts, read_n, record

HERE = Path(__file__).resolve().parent


def _chain(g: Graph, board: str = "") -> Node:
    a = g.add(Add(1, board))
    b = g.add(Add(2, board), {"x": a})
    return g.add(Add(3, board), {"x": a, "y": b})


# --- keys ---------------------------------------------------------------------------------


def test_key_covers_every_parameter_threads_and_inputs_but_not_labels() -> None:
    base = Node(Add(1))
    for f in dataclasses.fields(Add):
        value = getattr(base.stage, f.name)
        other = value + 1 if isinstance(value, int) else value + "x"
        assert Node(dataclasses.replace(base.stage, **{f.name: other})).key != base.key, f.name
    assert Node(Add(1), resources=Resources(threads=2)).key != base.key
    assert Node(Add(1), resources=Resources(memory_gb=4, gpus=1)).key == base.key
    assert Node(Add(1), label=Label(task="t", seed=3)).key == base.key
    up, up2 = Node(Add(5)), Node(Add(6))
    assert Node(Add(1), (("x", up),)).key != Node(Add(1), (("x", up2),)).key
    assert Node(Add(1), (("x", up),)).key != Node(Add(1), (("y", up),)).key


def test_graph_shares_identical_stages_and_orders_by_remaining_work() -> None:
    g = Graph()
    last = _chain(g)
    assert g.add(Add(1)) is next(iter(g)) and len(g) == 3
    p = g.priorities()
    first = next(iter(g))
    assert p[first.key] > p[last.key]  # the start of the chain has the most work after it
    with pytest.raises(ValueError, match="not in the graph"):
        g.add(Add(9), {"x": Node(Add(8))})


# --- the store ----------------------------------------------------------------------------


def _build(store: StageStore, node: Node) -> store_mod.StageOutput:
    return execute(task_of(node, store))


def test_store_reuses_and_records(tmp_path: Path) -> None:
    store = StageStore(tmp_path)
    g = Graph()
    last = _chain(g)
    outs = run_graph(g, store, InlineBackend())
    assert read_n(outs[last.key].path) == 1 + (2 + 1) + 3
    rec = record(outs[last.key].path)
    assert rec["key"] == last.key and rec["threads"] == 1 and set(rec["inputs"]) == {"x", "y"}
    listed = json.loads((outs[last.key].path / "checksums.json").read_text())["files"]
    assert listed["n.txt"]["size"] == len("7") and "_stage.json" in listed
    events: list = []
    again = run_graph(g, store, InlineBackend(), on_event=events.append)
    assert {e.status for e in events} == {"cached"} and again[last.key].path == outs[last.key].path
    assert not list(tmp_path.rglob("*.work"))


def test_a_killed_attempt_is_adopted_and_resumed(tmp_path: Path) -> None:
    node = Node(Parts(6, delay=0.3))
    clean = _build(StageStore(tmp_path / "clean"), node)
    store = StageStore(tmp_path / "killed")
    code = (
        f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
        "from graph_stages import Parts\n"
        "from collage.experiment.executors import execute, task_of\n"
        "from collage.experiment.graph import Node\n"
        "from collage.experiment.store import StageStore\n"
        f"execute(task_of(Node(Parts(6, delay=0.3)), StageStore({str(store.root)!r})))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 120
    while not list(store.root.glob("test-parts/.*.work/part2")) and time.monotonic() < deadline:
        assert proc.poll() is None, "the builder ended before it could be killed"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert store.lookup("test-parts", node.key) is None  # nothing looks finished
    out = _build(store, node)
    assert out.record["resumed"] is True
    pids = (out.path / "pids.txt").read_text().split()
    assert len(pids) == 2 and int(pids[0]) == proc.pid  # the second attempt continued the first
    assert read_n(out.path) == read_n(clean.path)
    assert (out.path / "part0").read_bytes() == (clean.path / "part0").read_bytes()


def _fake_attempt(store: StageStore, node: Node, *, heartbeat_age: float) -> Path:
    """An attempt folder owned by a process on another machine."""
    folder = store.root / node.kind / f".{node.key}.elsewhere-1-abc.work"
    folder.mkdir(parents=True)
    (folder / OWNER).write_text(json.dumps({"host": "elsewhere:0", "pid": 1, "started": ""}))
    beat = folder / store_mod.HEARTBEAT
    beat.touch()
    old = time.time() - heartbeat_age
    os.utime(beat, (old, old))
    (folder / "part0").write_text("999")  # must never leak into our result
    return folder


def test_another_machines_stale_attempt_is_left_alone(tmp_path: Path) -> None:
    store = StageStore(tmp_path)
    node = Node(Parts(3))
    stale = _fake_attempt(store, node, heartbeat_age=store_mod.LEASE_S + 60)
    out = _build(store, node)
    assert out.record["resumed"] is False and read_n(out.path) == 0 + 1 + 4
    assert stale.is_dir() and (stale / "part0").read_text() == "999"


def test_another_machines_live_attempt_is_waited_for(tmp_path: Path) -> None:
    store = StageStore(tmp_path)
    node = Node(Add(4))
    live = _fake_attempt(store, node, heartbeat_age=0)
    elsewhere = StageStore(tmp_path)

    def finish_elsewhere() -> None:  # the other machine commits its result a bit later
        time.sleep(1.0)
        (live / "part0").unlink()
        record_ = {"stage": node.kind}
        elsewhere._build_in(
            live,
            node.kind,
            node.key,
            lambda w: (w / "n.txt").write_text("4"),
            record_,
            False,
            lambda: 0.0,
        )

    t = threading.Thread(target=finish_elsewhere)
    t.start()
    out = _build(store, node)
    t.join()
    assert out.cached and read_n(out.path) == 4 and not (out.path / "pid.txt").exists()


def test_racing_attempts_leave_one_complete_result(tmp_path: Path, monkeypatch) -> None:
    """Two builders that cannot see each other (as on two machines whose heartbeats have
    not arrived yet) both build; the first rename wins, the loser uses the winner's."""
    node = Node(Parts(4, delay=0.1))
    store = StageStore(tmp_path)
    monkeypatch.setattr(store_mod.Attempt, "state", lambda self, now: "stale")
    outs: list = []
    builders = [threading.Thread(target=lambda: outs.append(_build(store, node))) for _ in range(2)]
    for b in builders:
        b.start()
    for b in builders:
        b.join()
    assert len(outs) == 2 and outs[0].path == outs[1].path
    assert sorted(o.cached for o in outs) == [False, True]
    assert read_n(outs[0].path) == 0 + 1 + 4 + 9
    assert store.verify(node.kind, node.key) == []
    assert not list((tmp_path / node.kind).glob(".*.work"))


def test_a_damaged_entry_is_found_and_rebuilt(tmp_path: Path) -> None:
    store = StageStore(tmp_path)
    node = Node(Add(7))
    out = _build(store, node)
    (out.path / "n.txt").write_text("8")  # same size, other content
    assert store.verify(node.kind, node.key) == [
        "n.txt does not match its checksum (changed or corrupt)"
    ]
    from collage.cache_verify import verify_tree

    entries, problems = verify_tree(tmp_path)
    assert entries == [out.path] and [p.kind for p in problems] == ["stage"]
    (out.path / "n.txt").write_text("")  # truncated: every lookup sees it
    assert store.lookup(node.kind, node.key) is None
    assert list((tmp_path / node.kind).glob(f".{node.key}.damaged-*"))
    again = _build(store, node)
    assert not again.cached and read_n(again.path) == 7
    (again.path / "_stage.json").write_text("{broken")
    assert store.lookup(node.kind, node.key) is None


def test_swapped_stage_folders_are_damage_not_each_others_output(tmp_path: Path, caplog) -> None:
    # Two entries of one kind, each consistent with its own checksums, swapped in place:
    # only the record's key tells them apart, and every lookup must read it.
    store = StageStore(tmp_path)
    a, b = Node(Add(7)), Node(Add(8))
    pa, pb = _build(store, a).path, _build(store, b).path
    tmp = pa.with_name("swap")
    os.rename(pa, tmp)
    os.rename(pb, pa)
    os.rename(tmp, pb)
    with caplog.at_level("WARNING", logger="collage.experiment.store"):
        assert store.lookup(a.kind, a.key) is None and store.lookup(b.kind, b.key) is None
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 2 and all("not this folder's" in w for w in warned)
    assert len(list((tmp_path / a.kind).glob(".*.damaged-*"))) == 2
    assert read_n(_build(store, a).path) == 7 and read_n(_build(store, b).path) == 8
    assert store.lookup(a.kind, a.key) is not None  # rebuilt entries are sound again


# --- executors ------------------------------------------------------------------------------


def test_local_pool_runs_in_parallel_within_its_cpus(tmp_path: Path) -> None:
    board = str(tmp_path / "board")
    g = Graph()
    # 10 and 11 must overlap (each waits for the other to start); 12 takes both cpus.
    a = g.add(Add(10, board, cpus=2, wait_for=11))
    b = g.add(Add(11, board, cpus=2, wait_for=10))
    big = g.add(Add(12, board, cpus=2, threads=2), {"a": a}, resources=Resources(threads=2))
    g.add(Add(13, board, cpus=2), {"b": b, "big": big})
    store = StageStore(tmp_path / "store")
    outs = run_graph(g, store, LocalBackend(cpus=2))
    assert read_n(outs[big.key].path) == 12 + 10
    pids = {(o.path / "pid.txt").read_text() for o in outs.values()}
    assert len(pids) >= 2 and str(os.getpid()) not in pids  # ran in pool workers


def test_capacity_packs_threads_and_lets_a_large_stage_run_alone() -> None:
    cap = Capacity(cpus=2, memory_gb=8, gpus=0)
    one = {"a": Node(Add(1))}
    assert cap.fits(Resources(threads=1), one)
    assert not cap.fits(Resources(threads=2), one)
    assert cap.fits(Resources(threads=4), {})  # larger than the machine: alone
    assert not cap.fits(Resources(memory_gb=9), one)
    assert not cap.fits(Resources(gpus=1), one)


def test_a_killed_pool_worker_is_retried_with_the_same_result(tmp_path: Path) -> None:
    node_stage = Parts(8, delay=0.25)
    clean = _build(StageStore(tmp_path / "clean"), Node(node_stage))
    store = StageStore(tmp_path / "pool")
    g = Graph()
    node = g.add(node_stage)
    events: list = []
    result: dict = {}
    runner = threading.Thread(
        target=lambda: result.update(
            run_graph(g, store, LocalBackend(cpus=2), on_event=events.append)
        )
    )
    runner.start()
    deadline = time.monotonic() + 120
    owner = None
    while time.monotonic() < deadline:
        found = list(store.root.glob("test-parts/.*.work/part3"))
        if found:
            owner = json.loads((found[0].parent / OWNER).read_text())
            break
        time.sleep(0.02)
    assert owner is not None and owner["pid"] != os.getpid()
    os.kill(owner["pid"], signal.SIGKILL)
    runner.join(timeout=300)
    assert not runner.is_alive()
    assert [e.status for e in events] == ["start", "retry", "start", "done"]
    assert "its worker died (killed by SIGKILL); retrying" in events[1].message
    out = result[node.key]
    assert out.record["resumed"] is True
    assert len((out.path / "pids.txt").read_text().split()) == 2
    assert read_n(out.path) == read_n(clean.path)
    for name in [f"part{i}" for i in range(8)] + ["n.txt"]:
        assert (out.path / name).read_bytes() == (clean.path / name).read_bytes()


@pytest.mark.parametrize("backend", ["inline", "local"])
def test_stage_errors_reach_the_caller(tmp_path: Path, backend: str) -> None:
    make = InlineBackend if backend == "inline" else (lambda: LocalBackend(cpus=1))
    g = Graph()
    g.add(Fail(user=True))
    with pytest.raises(UserError, match="a value the user got wrong"):
        run_graph(g, StageStore(tmp_path / "a"), make())
    g = Graph()
    g.add(Fail(user=False))
    if backend == "inline":  # a bug keeps its own traceback in this process
        with pytest.raises(ValueError, match="a bug"):
            run_graph(g, StageStore(tmp_path / "b"), make())
    else:
        with pytest.raises(StageFailed, match=r"(?s)a bug.*Traceback"):
            run_graph(g, StageStore(tmp_path / "b"), make())


def test_a_failed_local_pool_run_leaks_no_semaphore(tmp_path: Path) -> None:
    """A stage fails while another (holding tqdm's multiprocessing lock) runs: the pool's
    terminate() lets that worker exit normally, so Python warns of no leaked semaphore."""
    script = (
        "from pathlib import Path\n"
        "from collage.errors import UserError\n"
        "from collage.experiment.executors import LocalBackend, run_graph\n"
        "from collage.experiment.graph import Graph\n"
        "from collage.experiment.store import StageStore\n"
        "from graph_stages import Bar\n"
        "if __name__ == '__main__':\n"
        "    g = Graph()\n"
        f"    g.add(Bar(60.0, {str(tmp_path)!r}))\n"
        f"    g.add(Bar(0.0, {str(tmp_path)!r}, fail=True))\n"
        "    try:\n"
        f"        run_graph(g, StageStore({str(tmp_path / 'store')!r}), LocalBackend(cpus=2))\n"
        "    except UserError as err:\n"
        "        print('failed:', err)\n"
    )
    (tmp_path / "run.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    res = subprocess.run(
        [sys.executable, str(tmp_path / "run.py")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert res.returncode == 0 and "failed: test-bar: failed" in res.stdout, res.stderr[-3000:]
    assert (tmp_path / "bar-started").exists()  # the other stage was mid-run
    assert "leaked semaphore" not in res.stderr, res.stderr[-3000:]


def test_a_killed_ray_worker_is_retried_with_the_same_result(tmp_path: Path) -> None:
    ray = pytest.importorskip(
        "ray",
        reason="the ray extra is not installed (pip install -e '.[ray]'; make test installs it)",
    )
    from collage.experiment.executors import RayBackend

    node_stage = Parts(8, delay=0.25)
    clean = _build(StageStore(tmp_path / "clean"), Node(node_stage))
    store = StageStore(tmp_path / "ray")
    g = Graph()
    node = g.add(node_stage)
    # Ray's workers import the test stages from here, and this checkout's collage (not
    # whichever the environment installed: the executors' modules must be the driver's).
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": f"{HERE}{os.pathsep}{HERE.parent / 'src'}"}},
    )
    try:
        result: dict = {}
        runner = threading.Thread(
            target=lambda: result.update(run_graph(g, store, RayBackend(retries=2)))
        )
        runner.start()
        deadline = time.monotonic() + 180
        owner = None
        while time.monotonic() < deadline and owner is None:
            for part in store.root.glob("test-parts/.*.work/part3"):
                owner = json.loads((part.parent / OWNER).read_text())
            time.sleep(0.02)
        assert owner is not None and owner["pid"] != os.getpid()
        os.kill(owner["pid"], signal.SIGKILL)  # the Ray worker running the task
        runner.join(timeout=300)
        assert not runner.is_alive()
    finally:
        ray.shutdown()
    out = result[node.key]
    assert out.record["resumed"] is True
    assert len((out.path / "pids.txt").read_text().split()) == 2
    for name in [f"part{i}" for i in range(8)] + ["n.txt"]:
        assert (out.path / name).read_bytes() == (clean.path / name).read_bytes()


_DEAD_RAYLET = """
import os, sys
from pathlib import Path
from collage.errors import ResumableError
from collage.experiment.executors import InlineBackend, RayBackend, run_graph
from collage.experiment.graph import Graph
from collage.experiment.store import StageStore
from graph_stages import Add, Parts
if __name__ == "__main__":
    g = Graph()
    first = g.add(Parts(8, delay=0.5))
    g.add(Add(1), {"x": first})
    ray = sys.argv[2] == "ray"
    events = []
    try:
        run_graph(g, StageStore(sys.argv[1]), RayBackend("local") if ray else InlineBackend(),
                  on_event=lambda e: events.append(e))
    except ResumableError as err:
        # A file of its own: Ray's threads write to stdout at the same time (mid-line too)
        Path(sys.argv[1]).with_name("lost.txt").write_text("lost: " + str(err))
        os._exit(1)
    done = {e.node.kind: (e.status, e.output.record.get("resumed")) for e in events
            if e.output is not None}
    print("finished:", done["test-parts"], flush=True)
"""


def test_a_dead_raylet_stops_the_run_with_one_line_and_it_resumes(tmp_path: Path) -> None:
    """The local raylet killed while a stage runs: the next stage cannot be placed, and
    the run stops with ResumableError (the CLI's one line and exit 1); the same graph run
    again finishes, reusing or resuming the first stage."""
    pytest.importorskip("ray", reason="the ray extra is not installed")
    psutil = pytest.importorskip("psutil")
    (tmp_path / "run.py").write_text(_DEAD_RAYLET)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), *sys.path])}
    cmd = [sys.executable, str(tmp_path / "run.py"), str(tmp_path / "store")]
    proc = subprocess.Popen(
        [*cmd, "ray"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    deadline = time.monotonic() + 180
    while (
        time.monotonic() < deadline
        and proc.poll() is None
        and not list((tmp_path / "store").glob("test-parts/.*.work/part2"))
    ):
        time.sleep(0.05)
    raylets = []
    for p in psutil.Process(proc.pid).children(recursive=True):
        try:  # Ray's short-lived helpers may exit between listing and naming
            if "raylet" in p.name():
                raylets.append(p)
        except psutil.NoSuchProcess:
            pass
    assert raylets, proc.communicate(timeout=60)
    for p in raylets:
        p.kill()
    out, err = proc.communicate(timeout=180)
    # (Ray's own report of the raylet's death goes to stdout, from another thread, so the
    # script writes its line to a file of its own.)
    report = tmp_path / "lost.txt"
    said = report.read_text() if report.exists() else ""
    lost = re.findall(r"lost: (the Ray cluster was lost mid-run \(.*)$", said, re.M)
    assert proc.returncode == 1 and len(lost) == 1, (out[-2000:], err[-2000:])
    assert lost[0].endswith("rerun the same command to resume"), lost[0]
    again = subprocess.run([*cmd, "inline"], capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.strip() in ("finished: ('cached', False)", "finished: ('done', True)")


def test_ray_missing_is_one_line_saying_how_to_install(monkeypatch) -> None:
    from collage.experiment.executors import make_backend

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(UserError, match=r"pip install -e '\.\[ray\]'"):
        make_backend("ray")


def test_combine_refuses_a_copy_of_a_target_demonstration(tmp_path: Path) -> None:
    from collage.data.robomimic_writer import write_robomimic
    from collage.experiment.stages.common import DatasetSpec, open_data, write_dataset
    from collage.experiment.stages.data import Combine
    from policy_synth import reach_dataset

    def data_stage(name: str, ds) -> Path:  # type: ignore[no-untyped-def]
        folder = tmp_path / "generate" / name
        folder.mkdir(parents=True)
        write_robomimic(folder / "demos.hdf5", ds)
        write_dataset(folder, DatasetSpec(paths=("demos.hdf5",), name=name))
        return folder

    prior = data_stage("prior", reach_dataset(3, seed=1))
    target = data_stage("target", reach_dataset(2, seed=2))
    control = data_stage("control", reach_dataset(2, seed=3))
    out = tmp_path / "combine" / "ok"
    out.mkdir(parents=True)
    Combine("prior+control").run({"part:0": prior, "part:1": control, "target:t": target}, out)
    combined = open_data(out)  # relative to its own folder, like every store entry
    assert len(combined) == 5 and combined[3].key == "1:demo_0"
    copy = tmp_path / "combine" / "copy"
    copy.mkdir()
    with pytest.raises(UserError, match="is a copy of the target demonstration t episode"):
        Combine("prior+control").run({"part:0": prior, "part:1": target, "target:t": target}, copy)


def test_a_field_keyed_unless_default_moves_no_key_at_its_default() -> None:
    from collage.experiment.graph import Stage, keyed_unless_default, stage

    @stage("test-old-shape")
    class Old(Stage):
        n: int

    @stage("test-new-shape")
    class New(Stage):
        n: int
        device: str = keyed_unless_default("cpu")

    assert New(1).params() == Old(1).params() == {"n": 1}
    assert New(1, "cuda").params() == {"n": 1, "device": "cuda"}
    assert Node(New(1, "cuda")).key != Node(New(1)).key
