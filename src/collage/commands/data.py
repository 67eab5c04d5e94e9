"""`collage info` and `collage convert`: look at a dataset, write it as robomimic HDF5."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from collage.commands.quiet import quiet_option
from collage.commands.reader_options import reader_options


@click.command("info")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object for machines.")
@quiet_option
@reader_options
def info(path: Path, as_json: bool, reader: Any) -> None:
    """Episodes, frames, tasks with counts, keys and shapes, camera resolutions of PATH."""
    from collage.data import open_dataset
    from collage.data.summary import summarize

    ds = open_dataset(path, reader)
    summary = summarize(ds, progress=not as_json)
    if as_json:
        click.echo(json.dumps(summary.to_json()))
    else:
        click.echo(summary.to_text())


@click.command("convert")
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("dst", type=click.Path(path_type=Path))
@click.option(
    "--to", "target", type=click.Choice(["robomimic"]), required=True, help="Output format."
)
@click.option("--overwrite", is_flag=True, help="Replace DST if it exists.")
@quiet_option
@reader_options
def convert(src: Path, dst: Path, target: str, overwrite: bool, reader: Any) -> None:
    """Convert the dataset at SRC into one robomimic HDF5 file DST.

    Absent files stop it before anything is decoded; --skip-missing leaves those episodes
    out, --no-cameras (or --camera) converts without cameras whose videos are missing. Kept:
    robomimic filter keys (mask/), env_args and obs key names, the note that ee_pos is a
    state's first entries, the source's fps, robot and instruction source; rewards and dones
    the source lacks are written for robomimic but marked as filled in.
    """
    from collage.atomic import check_output
    from collage.data import open_dataset, write_robomimic
    from collage.data.robomimic_writer import ee_pos_key, source_meta
    from collage.data.summary import missing_advice, missing_text
    from collage.errors import UserError

    check_output(dst, overwrite=overwrite)
    ds = open_dataset(src, reader)
    absent = missing_text(ds)
    if absent:
        advice = missing_advice(ds, skip="--skip-missing", cameras="--no-cameras or --camera")
        raise UserError(f"{src}: {absent}; {advice}")
    out = write_robomimic(
        dst,
        ds,
        overwrite=overwrite,
        env_meta=ds.meta.get("env_args"),
        masks=ds.meta.get("masks"),
        ee_pos_source=ds.meta.get("ee_pos"),
        source_meta=source_meta(ds),
        ee_pos_key=ee_pos_key(ds),
    )
    skipped = ds.meta.get("skipped") or {}
    if skipped:
        click.echo(
            f"left out {len(skipped)} episodes whose files are absent (--skip-missing): "
            f"{', '.join(skipped)}"
        )
    click.echo(f"wrote {len(ds)} episodes to {out}")


commands: list[click.Command] = [info, convert]
