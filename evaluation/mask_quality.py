"""The segment stage's quality summary: its columns, and what they mean for a user.

The segment stage measures, per video, how often each agent was found, merged, uncertain or
relinked, how long it stayed motionless, how often something animal-sized was seen where no
agent was tracked, and how much its mask area drifted (:mod:`stages.segment.quality`); this
module holds the table's contract and turns it into one line in plain words
(:func:`quality_warning`) that ``bkind run`` and ``bkind status`` print and the report shows.
It is here, not in the segment stage, because the evaluate stage reads it too and a stage does
not import another stage's code.
"""

from __future__ import annotations

import pyarrow as pa

QUALITY_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("agent", pa.int16()),
        ("frames", pa.int32()),
        ("found", pa.float32()),
        ("merged", pa.float32()),
        ("uncertain", pa.float32()),
        ("uncertain_runs", pa.int32()),
        ("relinked", pa.float32()),
        ("still_s", pa.float32()),
        ("ghost_like", pa.float32()),
        ("untracked", pa.float32()),
        ("area_drift", pa.float32()),
    ]
)
"""Columns of ``<video>.quality.parquet`` (one row per agent slot, plus ``agent = 0``).

Shares are fractions of the video's frames. Agent rows: ``found`` (the agent has a mask),
``merged``, ``uncertain``, ``relinked`` (its flags), ``uncertain_runs`` (stretches of
consecutive frames with its ``UNCERTAIN`` flag), ``still_s`` (its longest motionless run, in
seconds), ``ghost_like`` (frames inside motionless runs of at least :data:`stages.segment.quality.STILL_RUN_S` seconds
in which animal-sized foreground was seen where no agent was tracked), ``area_drift`` (largest over
smallest median mask area of the video's tenths, at least 1 s each, in frames where the agent
is not merged with another; 1 = steady). ``agent = 0`` is the video:
``found`` is the share of frames with *every* agent found, ``merged`` / ``uncertain`` /
``relinked`` the share of frames where any agent has the flag, ``uncertain_runs`` the
stretches of frames in which any agent is uncertain, ``still_s``, ``ghost_like`` and
``area_drift`` the worst agent's, and ``untracked`` the share of frames in which
animal-sized foreground was seen where no agent was tracked (NaN on agent rows, and for imported masks,
which are measured without the video).
"""

MISSING_SHARE = 0.05
"""Warn when an agent is missing in more than this share of frames."""
GHOST_SHARE = 0.05
"""Warn when an agent is ghost-like (see :data:`QUALITY_SCHEMA`) in more than this share."""
UNTRACKED_SHARE = 0.05
"""Warn when animal-sized foreground is seen where no agent is in more than this share."""
MERGED_SHARE = 0.95
"""Warn when agents share one foreground blob in more than this share of frames: animals that
rest in contact do for long stretches (85% of the frames of a synthetic clip whose mice rest
touching for two thirds of it), but hardly ever in all of a video, as when one animal is
part of the background and the other is split in two (100%)."""
UNCERTAIN_SHARE = 0.05
"""Warn when identities are uncertain (the relinker could not tell look-alike animals apart
after they shared a blob) in more than this share of frames: each such stretch can end with
the animals' slots swapped, and nothing downstream can tell."""
AREA_DRIFT = 2.0
"""Warn when an agent's median mask area changes more than this factor across the video."""


def _percent(share: float) -> str:
    return f"{100 * share:.0f}%" if share >= 0.01 else f"{100 * share:.1f}%"


def quality_warning(video_id: str, quality: pa.Table) -> str | None:
    """One line saying, in plain words, what looks wrong with a video's masks and identities.

    ``None`` when nothing does.

    Parameters
    ----------
    video_id
        The video, named in the line.
    quality
        Its :func:`quality_table`.
    """
    rows = quality.to_pylist()
    problems = []
    for r in rows[1:]:
        if 1.0 - r["found"] > MISSING_SHARE:
            problems.append(
                f"animal {r['agent']} was not found in {_percent(1 - r['found'])} of frames"
            )
    ghosts = [r for r in rows[1:] if r["ghost_like"] > GHOST_SHARE]  # NaN compares False
    for r in ghosts:
        problems.append(
            f"animal {r['agent']} sits motionless in {_percent(r['ghost_like'])} of frames "
            "while something animal-sized is seen where no animal is tracked (it may be a "
            "ghost: the spot where an animal rested, not an animal)"
        )
    video = rows[0]
    if video["untracked"] > UNTRACKED_SHARE and not ghosts:  # a ghost says it already
        problems.append(
            f"something animal-sized is seen where no animal is tracked in "
            f"{_percent(video['untracked'])} of frames"
        )
    if video["merged"] > MERGED_SHARE:
        problems.append(
            f"the animals share one blob in {_percent(video['merged'])} of frames - one may be "
            "part of the background and another split in two, or they huddle"
        )
    for r in rows[1:]:
        if r["area_drift"] > AREA_DRIFT:
            problems.append(f"animal {r['agent']}'s mask size changes {r['area_drift']:.1f}-fold")
    lines = []
    if problems:
        lines.append(
            "masks look wrong: "
            + "; ".join(problems)
            + f". Check segment/{video_id}.quality.parquet and the masks; animals that rest "
            "can be part of the background"
        )
    if video["uncertain"] > UNCERTAIN_SHARE:
        runs = video["uncertain_runs"]
        lines.append(
            "identities may be swapped: look-alike animals shared a blob and no cue told "
            f"them apart afterwards in {runs} stretch{'es' if runs != 1 else ''} "
            f"({_percent(video['uncertain'])} of frames); their slots may be exchanged after "
            f"any of them. The frames carry the UNCERTAIN flag in segment/{video_id}"
            f".tracks.parquet and the worst are on segment/{video_id}.sheet.png"
        )
    if not lines:
        return None
    return f"video {video_id}: " + ". ".join([lines[0], *(x[0].upper() + x[1:] for x in lines[1:])])
