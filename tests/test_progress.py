"""Progress: stages report to the driver, which shows one whole line per running stage.

Two stages count on bars at once in the local pool (and one of them starts a helper
process with a bar of its own); nothing reaches the shared stderr from them, the driver
gets both stages' reports, and the run view, on a terminal and off one, writes whole
lines only: no bar fragments, no two stages on one line.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from collage import progress
from collage.commands.run_view import RunView
from collage.experiment.executors import Event, InlineBackend, LocalBackend, run_graph
from collage.experiment.graph import Graph
from collage.experiment.store import StageStore
from graph_stages import Counting, read_n


def _two_at_once(tmp_path: Path) -> Graph:
    board = str(tmp_path / "board")
    g = Graph()
    g.add(Counting(40, board=board, wait_for=60, warn="halfway to 40"))
    g.add(Counting(60, board=board, wait_for=40))
    return g


def test_two_concurrent_stages_report_to_the_driver_not_to_stderr(tmp_path: Path, capfd) -> None:
    events: list = []
    outs = run_graph(
        _two_at_once(tmp_path),
        StageStore(tmp_path / "s"),
        LocalBackend(cpus=2),
        on_event=events.append,
    )
    assert sorted(read_n(o.path) for o in outs.values()) == [40, 60]
    err = capfd.readouterr().err
    assert "\r" not in err and "tick" not in err and "helper" not in err, err
    assert "halfway" not in err  # a worker's log record travels to the driver too
    logs = [e for e in events if e.status == "log"]
    assert [e.message for e in logs] == ["WARNING graph_stages: halfway to 40"]
    assert logs[0].node.stage.steps == 40
    reports = [e for e in events if e.status == "progress"]
    keys = {e.node.key for e in reports}
    assert len(keys) == 2
    for key in keys:
        reps = [e.progress for e in reports if e.node.key == key]
        last = reps[-1]
        assert last.done == last.total and last.unit == "tick"
        assert last.desc == f"count to {last.total:g}"
        assert [r.done for r in reps] == sorted(r.done for r in reps)  # in order
        assert last.rate > 0
    # Both ran at once: a report of one arrived while the other was running.
    assert any(len(e.running) == 2 for e in reports)
    for o in outs.values():  # the report channel leaves nothing in the stage's output
        assert not list(o.path.glob(".progress*"))


class _Terminal(io.StringIO):
    """A terminal that understands the view's one control sequence ("up n lines, erase
    below") and remembers every screen it showed."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []
        self.partial = ""
        self.screens: list[list[str]] = []

    def isatty(self) -> bool:
        return True

    def write(self, text: str) -> int:
        for part in re.split(r"(\x1b\[\d+F\x1b\[J)", text):
            if m := re.fullmatch(r"\x1b\[(\d+)F\x1b\[J", part):
                assert not self.partial
                del self.lines[len(self.lines) - int(m.group(1)) :]
                continue
            assert "\x1b" not in part and "\r" not in part, repr(part)
            self.partial += part
            *whole, self.partial = self.partial.split("\n")
            self.lines.extend(whole)
        self.screens.append(list(self.lines))
        return len(text)


EVENT = re.compile(r"^\[ *\d+\.\d s\] \[ *\d+/2\] test-progress +.*  (started|done in .* s)$")
WARNING = "WARNING graph_stages: halfway to 40"
LINE = re.compile(
    r"^  ▸ test-progress [^▸]*  (running|count to (40|60): \d+/(40|60) tick .*)"
    r"  \(\d+ s\)$"
)


def test_the_terminal_shows_one_whole_line_per_running_stage(tmp_path: Path) -> None:
    term = _Terminal()
    view = RunView(term)
    with view.active():
        run_graph(
            _two_at_once(tmp_path), StageStore(tmp_path / "s"), LocalBackend(cpus=2), on_event=view
        )
    assert not term.partial
    for screen in term.screens:
        for line in screen:
            assert EVENT.match(line) or LINE.match(line) or line == WARNING, line
        block = [line for line in screen if line.startswith("  ▸")]
        assert screen[len(screen) - len(block) :] == block  # the block is at the bottom
    assert max(sum(line.startswith("  ▸") for line in s) for s in term.screens) == 2
    assert any("count to 60: " in line for s in term.screens for line in s)
    final = term.screens[-1]
    assert len(final) == 5 and WARNING in final  # the block cleared, the warning kept
    assert all(EVENT.match(line) for line in final if line != WARNING)


def test_off_a_terminal_plain_lines_at_an_interval(tmp_path: Path) -> None:
    out = io.StringIO()
    view = RunView(out, tty=False, interval=0.2)
    with view.active():
        run_graph(
            _two_at_once(tmp_path), StageStore(tmp_path / "s"), LocalBackend(cpus=2), on_event=view
        )
    text = out.getvalue()
    assert "\x1b" not in text and "\r" not in text
    lines = text.splitlines()
    progress_lines = [line for line in lines if "tick" in line]
    assert progress_lines
    for line in lines:
        assert re.match(r"^\[ *\d+\.\d s\] ", line) or line == WARNING, line
        assert line.count("test-progress") <= 2  # its own, and "running: the other"
    for line in progress_lines:
        assert re.search(r"test-progress +count to (40|60): \d+/(40|60) tick", line), line


def test_quiet_shows_nothing_but_failures(tmp_path: Path) -> None:
    out = io.StringIO()
    view = RunView(out, tty=True, quiet=True)
    g = Graph()
    g.add(Counting(5, delay=0.0))
    with view.active():
        run_graph(g, StageStore(tmp_path / "s"), InlineBackend(), on_event=view)
    assert out.getvalue() == ""


def test_log_records_go_above_the_running_lines(tmp_path: Path) -> None:
    import logging

    term = _Terminal()
    handler = logging.StreamHandler(term)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        view = RunView(term)
        with view.active():
            g = Graph()
            node = g.add(Counting(5, delay=0.0))
            view(Event(node, "start", total=1, running=(node,)))
            logging.getLogger("collage.test").warning("a warning while a stage runs")
            assert term.lines[-1].startswith("  ▸ test-progress")
            assert term.lines[-2] == "a warning while a stage runs"
        assert handler.stream is term
    finally:
        root.removeHandler(handler)


def test_outside_a_stage_bars_are_tqdm_and_inside_they_report() -> None:
    from tqdm.auto import tqdm

    b = progress.bar(3, desc="x", disable=True)
    assert isinstance(b, tqdm)
    b.close()
    got: list[progress.Report] = []
    with progress.reporting(got.append):
        for _ in progress.track(range(4), desc="loop", unit="ep"):
            pass
        with progress.bar(2, disable=True) as quiet:  # the caller's "no progress" holds
            quiet.update(2)
        progress.report(3, None, "shard", "one-off")
    progress.report(9, 9)  # outside a stage: nothing
    assert got.pop() == progress.Report("one-off", 3, None, "shard")
    assert got[0].done == 0 and got[-1].done == 4 and got[-1].total == 4
    assert all(r.desc == "loop" for r in got)
    assert got[-1].text().startswith("loop: 4/4 ep 100%")


@pytest.mark.parametrize(
    "rate,unit,text", [(12.5, "step", "12.5 step/s"), (0.25, "demo", "4 s/demo")]
)
def test_report_text_rates(rate: float, unit: str, text: str) -> None:
    assert text in progress.Report("d", 1, 10, unit, rate).text()


def test_ray_tasks_report_through_their_attempt_folder(tmp_path: Path) -> None:
    ray = pytest.importorskip(
        "ray",
        reason="the ray extra is not installed (pip install -e '.[ray]'; make test installs it)",
    )
    from collage.experiment.executors import RayBackend

    here = Path(__file__).resolve().parent
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": f"{here}:{here.parent / 'src'}"}},
    )
    try:
        g = Graph()
        node = g.add(Counting(50, delay=0.1))
        events: list = []
        outs = run_graph(g, StageStore(tmp_path / "s"), RayBackend(), on_event=events.append)
    finally:
        ray.shutdown()
    reps = [e.progress for e in events if e.status == "progress"]
    assert reps and all(r.desc == "count to 50" and r.unit == "tick" for r in reps)
    assert 0 < reps[-1].done <= 50
    assert not list(outs[node.key].path.glob(".progress*"))
