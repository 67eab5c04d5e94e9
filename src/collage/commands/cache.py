"""`collage cache verify PATH`: check every cache entry under PATH, bytes included."""

from __future__ import annotations

from pathlib import Path

import click


@click.group("cache")
def cache_group() -> None:
    """Inspect the caches (embedding store, stage cache)."""


@cache_group.command("verify")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--quick",
    is_flag=True,
    help="Only what every lookup checks (sizes, readable metadata, checksums of "
    "small files and of files touched since commit).",
)
def verify_command(path: Path, quick: bool) -> None:
    """Check every entry under PATH against the checksums recorded when it was committed.

    Exit 0 when every entry is sound, 1 when any is damaged (each problem is one line;
    an entry without its checksums.json is damaged), 2 when PATH holds no entries; a
    damaged entry is rebuilt by the next `collage embed` or `collage run` that needs it.
    """
    from collage.cache_verify import verify_tree
    from collage.errors import UserError

    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    entries, problems = verify_tree(path, deep=not quick)
    if not entries:
        raise UserError(f"no cache entries under {path}")
    for p in problems:
        click.echo(f"damaged: {p}")
    bad = len({p.entry for p in problems})
    click.echo(f"{len(entries)} entries, {bad} damaged")
    if problems:
        click.get_current_context().exit(1)


commands: list[click.Command] = [cache_group]
