"""Train / val / test by segment: the builders' rule (``segment_splits``) and the one split every
method uses (``diffcap.asset.splits.split_frames``), also for sets written before val existed."""
import json

import pytest

from diffcap.asset.splits import split_frames
from diffcap.core.errors import InputError
from diffcap.dataset.layout import TrainingSet, segment_splits

SCRIPT = ["000_neutral", "001_speech", "002_emotion:happy", "003_emotion:sad", "004_emotion:angry",
          "005_emotion:surprised", "006_emotion:disgusted", "007_emotion:afraid", "008_extreme:eyes_squeezed",
          "009_extreme:mouth_wide_open", "010_continuous"]


def test_segment_splits_spreads_val_and_test_over_the_script():
    val, test = segment_splits(SCRIPT, 0.2, 0.25)
    assert test == ["002_emotion:happy", "006_emotion:disgusted", "009_extreme:mouth_wide_open"]
    assert val == ["004_emotion:angry", "010_continuous"]
    assert segment_splits(["a", "b"], 0.2, 0.25) == ([], ["b"])  # too few segments: no val
    assert segment_splits(["a", "b", "c"], 0.2, 0.25) == (["b"], ["c"])
    for n in range(3, 30):
        names = [f"s{k:02d}" for k in range(n)]
        val, test = segment_splits(names, 0.2, 0.25)
        assert "s00" not in val + test and not set(val) & set(test)
        assert len(test) == max(1, round(0.25 * n)) and len(set(val)) == len(val) >= 1
    with pytest.raises(InputError, match="need >= 2"):
        segment_splits(["a"], 0.2, 0.25)


def _index(tmp_path, split):
    frames = [{"id": k, "time": k / 24, "segment": s, "cameras": False} for k, s in enumerate(SCRIPT)]
    (tmp_path / "index.json").write_text(json.dumps(
        {"format": "diffcap.training_set", "version": 1, "source": "ground_truth", "views": ["v00"], "crop_size": 8,
         "geometry_size": 8, "texture_size": 8, "frames": frames, "split": split}))
    return TrainingSet.open(tmp_path, check_files=False)


def test_split_frames_uses_the_sets_val_and_derives_it_for_old_sets(tmp_path):
    val, test = segment_splits(SCRIPT, 0.2, 0.25)
    train = [s for s in SCRIPT if s not in val + test]
    sp = split_frames(_index(tmp_path, {"train": train, "val": val, "test": test}))
    assert sp.val == [4, 10] and sp.test == [2, 6, 9] and sp.train == [0, 1, 3, 5, 7, 8]
    assert sp.segments["val"] == val
    old = split_frames(_index(tmp_path, {"train": SCRIPT[:8], "test": SCRIPT[8:]}))  # written before val
    assert old.test == [8, 9, 10] and old.val == [2, 6] and 0 in old.train  # val from train segments only
    assert not set(old.val) & set(old.train)
    with pytest.raises(InputError, match="in both train and val"):
        _index(tmp_path, {"train": SCRIPT, "val": SCRIPT[:1], "test": []})
