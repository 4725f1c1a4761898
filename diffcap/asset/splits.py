"""The one train / validation / test split of a training set, by segment, for every method.

The asset trainer selects ``best.pt`` on ``val`` and reports ``test`` once, after training; the
baselines of the evaluation stage take the same split from :func:`split_frames`, so every
method is compared on the same held-out frames. The split is the training set's own
(``index.json`` ``split``, written by the builders with :func:`diffcap.dataset.layout.segment_splits`).
A set written before val existed (only train/test) gets its val segments from its train
segments by the same rule, so old sets still never select on test.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..core.errors import InputError
from ..dataset.layout import TrainingSet, segment_splits


@dataclass(frozen=True)
class Split:
    """Frame indices (positions in ``TrainingSet.frames``, sorted) and the segments of each split.

    Fields:
        train, val, test: list[int] frame indices; never overlapping, whole segments each.
        segments: {"train": [...], "val": [...], "test": [...]} segment names.
    """

    train: list[int]
    val: list[int]
    test: list[int]
    segments: dict[str, list[str]]

    def to_json(self, ts: TrainingSet) -> dict:
        """Segments and frame ids per split (what run folders record)."""
        return {k: {"segments": self.segments[k], "frames": [ts.frames[i].id for i in getattr(self, k)]}
                for k in ("train", "val", "test")}


def split_frames(ts: TrainingSet, val_fraction: float = 0.2) -> Split:
    """The split of ``ts`` (see module doc); ``val_fraction`` only applies to sets without val.

    A set of too few segments for a val split (fewer than 3 train segments and none stored) gets
    an empty ``val``: the trainer then selects nothing (``best.pt`` is the final model).

    Raises:
        InputError: no training frames.
    """
    order = list(dict.fromkeys(f.segment for f in ts.frames))  # segments in time order
    of = {f.segment: f.split for f in ts.frames}
    if not any(s == "val" for s in of.values()):
        train_segs = [s for s in order if of[s] == "train"]
        if len(train_segs) >= 3:
            _, val = segment_splits(train_segs, 0.0, val_fraction)  # val picked as test is, from train
            of |= {s: "val" for s in val}
    segs = {k: [s for s in order if of[s] == k] for k in ("train", "val", "test")}
    idx = {k: [i for i, f in enumerate(ts.frames) if of[f.segment] == k] for k in ("train", "val", "test")}
    if not idx["train"]:
        raise InputError(f"training set {ts.root}: no training frames")
    return Split(idx["train"], idx["val"], idx["test"], segs)
