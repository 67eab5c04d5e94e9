"""`collage export RUN_DIR --task T --method M --format lerobot|robomimic OUT`: a method's
training mixture (D_target, every retrieved set it draws from, their sampling weights) as
a dataset other training stacks read (collage.export; docs/deploy.md)."""

from __future__ import annotations

from pathlib import Path

import click

from collage.commands.quiet import quiet_option
from collage.export.formats import FORMATS, VIDEO_MODES


@click.command("export")
@click.argument("run_dir", type=click.Path())
@click.argument("out", type=click.Path())
@click.option("--task", default=None, help="The target task (needed when the run has several).")
@click.option("--method", default=None, help="The method whose mixture to export.")
@click.option(
    "--seed",
    type=int,
    default=None,
    help="The training seed (the mixture is the same for every seed; any one).",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    required=True,
    help="robomimic: one HDF5 with per-frame weights; lerobot: a v3.0 dataset.",
)
@click.option(
    "--video",
    type=click.Choice(VIDEO_MODES),
    default="lossless",
    show_default=True,
    help="LeRobot: how camera frames are stored.",
)
@click.option(
    "--fps",
    type=float,
    default=None,
    help="LeRobot: the frame rate to record (default: the target data's).",
)
@quiet_option
def export_command(
    run_dir: str,
    out: str,
    task: str | None,
    method: str | None,
    seed: int | None,
    fmt: str,
    video: str,
    fps: float | None,
    quiet: bool,
) -> None:
    """Write the mixture that METHOD trained on for TASK in RUN_DIR (a finished `collage
    run` folder) into the new folder OUT, with sampling weights that reproduce the
    method's own sampling exactly, and each episode's provenance."""
    from collage.data import open_dataset
    from collage.errors import UserError
    from collage.experiment.stages import open_data
    from collage.export import export_mixture
    from collage.policy.catalog import RunOutputs
    from collage.retrieval import read_matches

    if fps is not None and not (0 < fps < 10_000):
        raise UserError(f"--fps: {fps:g} is not a frame rate (0 < fps < 10000)")
    # Seeds train on one mixture: several seeds of one task and method are one answer.
    entry = RunOutputs.load(run_dir).select(task, method, seed, where=run_dir, any_seed=True)
    missing = [
        p
        for p in (
            entry.target,
            *(s.retrieved for s in entry.sets),
            *((entry.prior,) if entry.prior else ()),
            *(s.prior for s in entry.sets if s.prior),
        )
        if not Path(p).exists()
    ]
    if missing:
        raise UserError(
            f"{run_dir}: {missing[0]} (an input of {entry.label}) is gone from "
            "the cache; rerun `collage run` to rebuild it"
        )
    target = open_data(Path(entry.target))
    sets = {s.name: open_dataset(s.retrieved) for s in entry.sets}
    matches = {s.name: read_matches(s.matches) for s in entry.sets}
    prior = open_data(Path(entry.prior)) if entry.prior else None
    # Sets store only the frames their policies read; the export's come from the prior.
    frames_from = {s.name: open_data(Path(s.prior)) for s in entry.sets if s.prior}
    summary = export_mixture(
        target,
        sets,
        entry.mixing,
        entry.weights,
        out,
        fmt,  # type: ignore[arg-type]
        prior=prior,
        matches=matches,
        fps=fps,
        video=video,
        frames_from=frames_from,
        progress=not quiet,
    )
    click.echo(
        f"wrote {summary.out}: {summary.n_episodes} episodes, {summary.n_frames} "
        f"frames ({summary.n_anchor_frames} sampled), {summary.bytes / 1e6:.1f} MB, "
        f"{summary.seconds:.1f} s"
    )
    for name, w in summary.set_weights.items():
        click.echo(f"  {name:<12} share of draws {w:.3f}")


commands = [export_command]
