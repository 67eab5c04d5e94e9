"""`collage run CONFIG`, `collage report RUN_DIR` and `collage demo`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click

from collage.errors import UserError
from collage.experiment.executors import EXECUTORS
from collage.settings import SET_HELP


def _check_run_dir(run_dir: Path, cfg: Any, overwrite: bool, *, dry_run: bool = False) -> str:
    """A run folder belongs to one configuration: reusing it resumes, another is refused.
    A dry run writes nothing, so it is shown the plan instead: the returned note says the
    folder holds another configuration ("" when it does not)."""
    old = run_dir / "config.json"
    if not old.is_file() or overwrite:
        return ""
    try:
        recorded = json.loads(old.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        recorded = err
    if not isinstance(recorded, dict):  # not written by a run: not another configuration
        why = "not valid JSON" if isinstance(recorded, Exception) else "not a config object"
        raise UserError(
            f"{run_dir}: config.json is damaged ({why}); pass --overwrite to replace it (the "
            "cached stages are kept), or choose another --run-dir"
        )
    if _same_config(recorded, json.loads(json.dumps(cfg.to_dict()))):
        return ""
    if dry_run:
        return (
            f"{run_dir} holds a run of a different configuration (see its config.toml): "
            "this plan is what --overwrite or another --run-dir would run"
        )
    raise UserError(
        f"{run_dir}: holds a run of a different configuration (see its config.toml); "
        "choose another --run-dir, or pass --overwrite to replace its results"
    )


def _same_config(recorded: Any, current: Any) -> bool:
    """Whether a run folder's recorded config is this one. A setting the recorded one lacks
    is one a newer collage added (new settings default to what the code did before), so it
    does not make the configs differ; any other difference does."""
    if isinstance(recorded, dict) and isinstance(current, dict):
        return set(recorded) <= set(current) and all(
            _same_config(v, current[k]) for k, v in recorded.items()
        )
    return bool(recorded == current)


def _write_config(run_dir: Path, cfg: Any) -> None:
    import json

    from collage.atomic import atomic_file

    run_dir.mkdir(parents=True, exist_ok=True)
    with atomic_file(run_dir / "config.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(cfg.to_dict(), indent=1, sort_keys=True) + "\n")


def print_dry_run(runner: Any, plan: Any = None) -> None:
    plan = plan or runner.plan()
    rows = runner.dry_run(plan)
    todo = sum(not r.cached for r in rows)
    click.echo(
        f"{len(rows)} stages: {len(rows) - todo} cached, {todo} to do "
        f"(executor {runner.cfg.run.executor}, cache {runner.store.root})"
    )
    click.echo(
        f"{'stage':<9} {'key':<12} {'status':<7} {'threads':>7} {'mem GB':>6} {'gpus':>4}  label"
    )
    for r in rows:
        res = r.resources
        click.echo(
            f"{r.kind:<9} {r.key[:12]:<12} {'cached' if r.cached else 'todo':<7} "
            f"{res.threads:>7} {res.memory_gb:>6g} {res.gpus:>4g}  {r.label}"
        )
    if cost := plan.offline_cost():
        click.echo(cost)


def run_experiment(
    config_path: str | None,
    run_dir: str | None,
    *,
    text: str | None = None,
    overwrite: bool = False,
    report: bool = True,
    overrides: tuple[str, ...] = (),
    dry_run: bool = False,
    quiet: bool = False,
    until: str | None = None,
    footer: str = "",
) -> Path:
    """Validate, run every stage (with `until`, only the stages of that kind and what they
    need), write the report; return the run folder. Stage lines go to stderr (see
    `RunView`); `quiet` keeps only failures and the results; `footer` ends the summary."""
    import sys

    from collage.commands.run_view import RunView
    from collage.experiment.config import load_config, parse_config
    from collage.experiment.report import write_report
    from collage.experiment.runner import Runner

    if text is not None:
        cfg = parse_config(text, config_path or "<demo config>", overrides=overrides)
    else:
        assert config_path is not None
        cfg = load_config(config_path, overrides=overrides)
    out = Path(run_dir) if run_dir else Path("runs") / cfg.run.name
    differs = _check_run_dir(out, cfg, overwrite, dry_run=dry_run)
    t0 = time.perf_counter()
    view = RunView(sys.stderr, quiet=quiet)
    runner = Runner(cfg, out, progress=view)
    runner.validate()  # everything checkable is checked before the first stage runs
    plan = runner.plan()
    if until:
        plan = plan.until(until)
    if dry_run:
        _echo_notes(runner.notes)
        print_dry_run(runner, plan)
        if differs:
            click.echo(differs)
        return out
    _write_config(out, cfg)
    # said before the work (on stdout, with the results: stderr is the stage lines' and
    # a failure's one line)
    _echo_notes(runner.notes)
    if cost := plan.offline_cost():
        click.echo(cost)
    with view.active():
        results = runner.run(plan)
    click.echo("")
    click.echo(summary_text(results, cfg.run.name, len(cfg.run.seeds)))
    _echo_notes(runner.notes, lead="\n")
    if cost:
        click.echo(f"\n{cost}")
    if footer:
        click.echo(footer)
    _echo_policies(out, runner, results)
    if report:
        md, html = write_report(out)
        click.echo(f"\nReport: {html}\n        {md}")
    click.echo(f"Total time: {time.perf_counter() - t0:.0f} s (run folder {out})")
    return out


def _echo_notes(notes: list[str], *, lead: str = "") -> None:
    """What the run chose for the user (defaults fitted to the data, episodes left out)."""
    if notes:
        text = "\n".join(f"  {n}" for n in notes)
        click.echo(f"{lead}Chosen for this data (set the keys to choose):\n{text}")


def summary_text(results: Any, name: str, seeds: int) -> str:
    """The end-of-run summary: success (or, without rollouts, the held-out
    log-likelihood), the curve, the reading against BC, which method to deploy and why,
    the weights with their scores and warnings, and where the retrieved data came from."""
    from collage.experiment.report import (
        format_curve_text,
        format_decision_text,
        format_offline_text,
        format_reading_text,
        format_sources_text,
        format_table_text,
        format_weights_text,
    )

    blocks: list[str] = []
    if results.evaluations or not results.offline:
        blocks.append(f"Success rate (%) — {name}, {seeds} seed(s):\n" + format_table_text(results))
    if offline := format_offline_text(results):
        blocks.append(
            (
                "No rollouts in this run: offline evaluation only.\n"
                if not results.evaluations
                else ""
            )
            + offline
        )
    if curve := format_curve_text(results):
        blocks.append(
            "Average over the targets against training steps (snapshots of the "
            "same trainings, [eval].at_steps):\n" + curve
        )
    for lines in (
        format_reading_text(results),
        format_decision_text(results),
        format_weights_text(results),
        format_sources_text(results),
    ):
        if lines:
            blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _echo_policies(out: Path, runner: Any, results: Any, most: int = 12) -> None:
    """Where the final policies are (policies/...) and how to serve one: the one the
    run's ranking deploys for the first target (else the first policy)."""
    from collage.experiment.report import statistics_of

    published = runner.published
    if published is None or not published.policies:
        return
    found = published.policies
    click.echo(f"\nPolicies ({len(found)}; index {out / 'outputs.json'}):")
    for p in found[:most]:
        click.echo(f"  {out / p.checkpoint}")
    if len(found) > most:
        click.echo(f"  ... and {len(found) - most} more under {out / 'policies'}")
    first = found[0]
    best = {r.task: r.best for r in statistics_of(results).rankings}.get(first.task)
    pick = next((p for p in found if p.task == first.task and p.method == best), first)
    click.echo(
        f"Serve one: collage serve {out} --task {pick.task} --method {pick.method} "
        f"--seed {pick.seed}"
    )


_SET = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="TABLE.KEY=VALUE",
    help=SET_HELP.format(root="the config", example="retrieval.k=50"),
)


@click.command("run")
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--run-dir", type=click.Path(file_okay=False), help="Default: runs/<run.name>.")
@click.option(
    "--executor",
    type=click.Choice(EXECUTORS),
    default=None,
    help="Where stages run (overrides [run].executor): inline (this process), "
    "local (a process pool; default), ray (a Ray cluster).",
)
@_SET
@click.option(
    "--dry-run",
    is_flag=True,
    help="Print the stage graph (key, cached or to run, resources); run nothing.",
)
@click.option(
    "--until",
    metavar="KIND",
    default=None,
    help="Run only the stages of this kind and what they need (a stage kind, as "
    "--dry-run lists them; e.g. weigh: the retrieved sets, their precision and "
    "the weights, before any training); the report shows what they give. The "
    "same command without it goes on from there.",
)
@click.option("--overwrite", is_flag=True, help="Reuse a run folder made for another config.")
@click.option("--no-report", is_flag=True, help="Skip writing the report.")
@click.option(
    "-q", "--quiet", is_flag=True, help="No stage lines or progress: only failures and the results."
)
def run_command(
    config: str,
    run_dir: str | None,
    executor: str | None,
    overrides: tuple[str, ...],
    dry_run: bool,
    until: str | None,
    overwrite: bool,
    no_report: bool,
    quiet: bool,
) -> None:
    """Run (or resume) the experiment in CONFIG.toml: every stage, method and seed.

    While it runs, each running stage has a line on stderr with its progress (redrawn
    in place on a terminal; a plain line every 30 s in a log)."""
    if executor:
        overrides = (*overrides, f"run.executor={executor!r}")
    run_experiment(
        config,
        run_dir,
        overwrite=overwrite,
        report=not no_report,
        overrides=overrides,
        dry_run=dry_run,
        quiet=quiet,
        until=until,
    )


@click.command("report")
@click.argument("run_dir", type=click.Path(file_okay=False))
def report_command(run_dir: str) -> None:
    """Render RUN_DIR/report/report.md and report.html from a run's results."""
    from collage.experiment.report import write_report

    md, html = write_report(run_dir)
    click.echo(f"{html}\n{md}")


@click.command("demo")
@click.option("--run-dir", type=click.Path(file_okay=False), default="runs/demo", show_default=True)
@click.option(
    "--executor",
    type=click.Choice(EXECUTORS),
    default=None,
    help="Where stages run (default: local, a process pool).",
)
@_SET
@click.option("--dry-run", is_flag=True, help="Print the stage graph; run nothing.")
@click.option(
    "-q", "--quiet", is_flag=True, help="No stage lines or progress: only failures and the results."
)
def demo_command(
    run_dir: str, executor: str | None, overrides: tuple[str, ...], dry_run: bool, quiet: bool
) -> None:
    """The embedded demo: Meta-World, a small ML45 prior, COLLAGE vs baselines (CPU).

    The demo's run folder is its own: a demo config of another version replaces the
    results there (finished stages of the same settings are still reused).
    """
    from collage.experiment.demo import DEMO_CONFIG, DEMO_EVIDENCE

    if executor:
        overrides = (*overrides, f"run.executor={executor!r}")
    if not any(o.split("=", 1)[0].strip() == "run.cache" for o in overrides):
        # the demo keeps its stages in its own folder: trying it fills no user cache
        overrides = (f"run.cache={json.dumps(str(Path(run_dir) / 'cache'))}", *overrides)
    run_experiment(
        None,
        run_dir,
        text=DEMO_CONFIG,
        overwrite=True,
        overrides=overrides,
        dry_run=dry_run,
        quiet=quiet,
        footer=DEMO_EVIDENCE,
    )


commands: list[click.Command] = [run_command, report_command, demo_command]
