"""`collage generate metaworld`: scripted-expert demonstrations, one HDF5 file per task;
`collage generate libero --replay`: LIBERO demos re-rendered with depth, masks, calibration."""

from __future__ import annotations

import os
from pathlib import Path

import click

from collage.commands.quiet import quiet_option


@click.group("generate")
def generate() -> None:
    """Generate demonstration datasets from simulators."""


@generate.command("metaworld")
@quiet_option
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Folder for the per-task files (<task>.hdf5).",
)
@click.option(
    "--split", default=None, help="Task split: ml45-train, ml45-test or mt50 (or use --tasks)."
)
@click.option("--tasks", default=None, help="Comma-separated task names, e.g. door-lock,reach.")
@click.option(
    "--demos", type=int, default=10, show_default=True, help="Successful demonstrations per task."
)
@click.option(
    "--image-size", type=int, default=128, show_default=True, help="Square image side in pixels."
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Run seed in [0, 10000); attempt k uses simulator seed seed*100000+k.",
)
@click.option(
    "--workers",
    type=int,
    default=None,
    help="Worker processes (default: CPU count; 0 runs in this process).",
)
@click.option(
    "--camera",
    default="corner",
    show_default=True,
    help="Fixed camera: corner, corner2, corner3, corner4 or topview.",
)
@click.option("--no-render", is_flag=True, help="Low-dimensional data only: no images.")
@click.option(
    "--post-success-steps",
    type=int,
    default=10,
    show_default=True,
    help="Steps kept after the simulator first reports success.",
)
def metaworld(
    out: Path,
    split: str | None,
    tasks: str | None,
    demos: int,
    image_size: int,
    seed: int,
    workers: int | None,
    camera: str,
    no_render: bool,
    post_success_steps: int,
) -> None:
    """Meta-World expert demos: RGB, depth, mask, calibration, state, actions, language.

    Only successful demonstrations are kept; a rerun skips tasks already written.
    """
    from collage.envs.metaworld import GenerateConfig, generate_demos, resolve_tasks

    config = GenerateConfig(
        out=out,
        tasks=resolve_tasks(split, tasks),
        demos=demos,
        image_size=image_size,
        seed=seed,
        workers=(os.cpu_count() or 1) if workers is None else workers,
        camera=camera,
        render=not no_render,
        post_success_steps=post_success_steps,
    )
    report = generate_demos(config)
    for path in report.written:
        click.echo(f"wrote {path} ({report.attempts[path.stem]} attempts)")
    if report.skipped:
        click.echo(f"skipped {len(report.skipped)} finished task(s) in {out}")


@generate.command("libero")
@quiet_option
@click.option(
    "--replay",
    "source",
    type=click.Path(path_type=Path),
    required=True,
    help="A LIBERO HDF5 file (with `states`) or a folder of them.",
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Output file (for a file) or folder (for a folder; same file names).",
)
@click.option(
    "--suite", default=None, help="LIBERO suite of the demos (default: found from the file)."
)
@click.option(
    "--task", default=None, help="LIBERO task name (default: the file's BDDL, name or instruction)."
)
@click.option(
    "--workers",
    type=int,
    default=0,
    show_default=True,
    help="Worker processes, one file each (0 runs in this process).",
)
@click.option("--overwrite", is_flag=True, help="Replace output files that exist.")
def libero(
    source: Path, out: Path, suite: str | None, task: str | None, workers: int, overwrite: bool
) -> None:
    """Replay a LIBERO dataset's stored states; write the same demos with depth and masks.

    Depth (meters), masks (robot 1, objects 2, else 0) and intrinsics/extrinsics are added
    pixel for pixel and in the orientation of the stored RGB. Needs LIBERO (`make libero`).
    """
    from collage.envs.libero.replay import describe, replay_dataset

    report = replay_dataset(
        source, out, suite=suite, task=task, workers=workers, overwrite=overwrite
    )
    for result in report.written:
        click.echo(describe(result))
    if report.skipped:
        click.echo(f"skipped {len(report.skipped)} file(s) already in {out}")


commands: list[click.Command] = [generate]
