"""Why a target segment shows no match: computed from the segment, the prior and the kind.

The report draws a figure per target segment; a set with nothing to show for a segment
gets one line saying why, from the facts that decide it (the segment's length against
the prior episodes' under S-DTW's step pattern, the kind matching whole demonstrations,
matches whose prior episodes have no frames of the camera shown), never a guess. What no
rule here explains falls back to the retrieval's own notes (summary.json "notes").
"""

from __future__ import annotations

from collections.abc import Sequence


def why_unmatched(
    seg_len: int,
    prior_lengths: Sequence[int],
    *,
    kind: str,
    pattern: str,
    per_episode: bool,
    episode_key: str,
    notes: Sequence[str] = (),
) -> str:
    """The reason a retrieved set of `kind` has no match for a `seg_len`-frame segment of
    target demonstration `episode_key`."""
    lengths = [int(n) for n in prior_lengths]
    longest = max(lengths, default=0)
    if longest == 0:
        return "the prior has no episode with frames"
    if per_episode:
        return _with_notes(
            f"{kind} retrieval matches whole demonstrations (one vector each); it retrieved "
            f"none for target demonstration {episode_key}",
            notes,
        )
    if kind == "sdtw" and pattern == "strap" and longest < seg_len:
        return (
            f"{seg_len}-frame segment; the longest of the prior's {len(lengths)} episodes has "
            f"{longest} frames, and S-DTW's strap step pattern matches a segment only inside "
            'an episode at least as long ([retrieval].pattern = "symmetric" matches shorter '
            "ones; a smaller [segment].min_length or epsilon cuts shorter segments)"
        )
    return _with_notes(f"{kind} retrieval returned no match for this segment", notes)


def not_shown(n: int, camera: str, episodes: Sequence[str]) -> str:
    """The reason `n` matches are not drawn: their prior episodes lack `camera`'s RGB."""
    shown = ", ".join(sorted(set(episodes))[:3]) + (" ..." if len(set(episodes)) > 3 else "")
    return (
        f"{n} match(es), not drawn: prior episode(s) {shown} have no RGB frames of camera "
        f"{camera!r}, the camera the target segment is shown with"
    )


def _with_notes(line: str, notes: Sequence[str]) -> str:
    return f"{line} (retrieval notes: {'; '.join(notes)})" if notes else line
