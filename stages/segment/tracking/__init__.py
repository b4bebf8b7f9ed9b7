"""Identity tracking for ``method: background``: blob splitting, assignment and relinking.

Where to change what:

:mod:`stages.segment.tracking.blobs`
    The candidate agent masks of a frame: :class:`~stages.segment.tracking.blobs.Segment`,
    and how a blob shared by several agents is split (Gaussian mixture, seeded watershed,
    k-means).
:mod:`stages.segment.tracking.tracker`
    The frame-by-frame :class:`~stages.segment.tracking.tracker.Tracker`: what each agent
    predicts, the assignment cost and motion gate, fragments, lost agents and births.
:mod:`stages.segment.tracking.relink`
    :func:`~stages.segment.tracking.relink.relink`: after the pass, identities are
    re-checked where agents separate after sharing a blob, and swapped when appearance and
    motion clearly ask for it.
"""
