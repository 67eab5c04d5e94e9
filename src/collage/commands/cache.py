"""`collage cache verify PATH`: check every cache entry under PATH, bytes included."""

from __future__ import annotations

from pathlib import Path

import click


@click.group("cache")
def cache_group() -> None:
    """Inspect the caches (embedding store, stage cache)."""


@cache_group.command("verify")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True,
              help="Only the cheap checks (sizes, readable metadata), no checksums.")
def verify_command(path: Path, quick: bool) -> None:
    """Check every entry under PATH against the checksums recorded when it was committed.

    Exit 0 when every entry is sound, 1 when any is damaged (each problem is one line);
    a damaged embedding entry is rebuilt by the next `collage embed` of its dataset.
    """
    from collage.errors import UserError
    from collage.integrity import MANIFEST, read_manifest, verify_tree

    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    entries, problems = verify_tree(path, deep=not quick)
    for p in problems:
        click.echo(f"damaged: {p}")
    unchecked = [e for e in entries if read_manifest(e) is None]
    note = (f" ({len(unchecked)} without {MANIFEST}: contents checked, bytes not)"
            if unchecked and not quick else "")
    bad = len({p.entry for p in problems})
    click.echo(f"{len(entries)} entries, {bad} damaged{note}")
    if problems:
        click.get_current_context().exit(1)


commands: list[click.Command] = [cache_group]
