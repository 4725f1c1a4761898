"""Property-based tests of the parsers a user's files and arguments reach: Live Link CSV, TOML
presets and typed configs, ``--set`` and ``--frames``, EXR files, calibration files, checkpoints.
Random and mutated inputs must give a result or the one-line error (a DiffcapError), never another
exception. Each property runs ~50 examples (hypothesis, no deadline)."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diffcap.core.errors import DiffcapError

QUICK = settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck))


def _mutate(data: bytes, edits) -> bytes:
    """Apply (position fraction, kind, byte) edits: overwrite, insert, delete, truncate."""
    b = bytearray(data)
    for frac, kind, val in edits:
        if not b:
            break
        i = min(int(frac * len(b)), len(b) - 1)
        if kind == 0:
            b[i] = val
        elif kind == 1:
            b.insert(i, val)
        elif kind == 2:
            del b[i]
        else:
            del b[i:]
    return bytes(b)


EDITS = st.lists(st.tuples(st.floats(0, 1), st.integers(0, 3), st.integers(0, 255)), min_size=1, max_size=6)


def _ok_or_one_line(fn, *args):
    """fn(*args) returns, or raises a DiffcapError whose message is one line."""
    try:
        return fn(*args)
    except DiffcapError as exc:
        assert "\n" not in str(exc), str(exc)
        return exc


# ----------------------------------------------------------------------------- Live Link CSV
@pytest.fixture(scope="module")
def csv_bytes(tmp_path_factory):
    from diffcap.performer.arkit_csv import ARKIT_SHAPES, read_csv, write_csv
    from diffcap.performer.performance import Performance

    names = tuple(ARKIT_SHAPES)
    t = np.arange(4) / 24.0
    W = np.random.default_rng(0).uniform(0, 1, (4, len(names))).astype(np.float32)
    A = np.zeros((4, 3))
    perf = Performance(names, t, W, t.copy(), A, np.zeros_like(A), 4 / 24.0, 24.0, 0, (("csv", 0.0, t[-1]),))
    p = tmp_path_factory.mktemp("csv") / "take.csv"
    write_csv(p, perf)
    read_csv(p, names)  # the unmutated file parses
    return p.read_bytes(), names


@QUICK
@given(edits=EDITS, prefix=st.sampled_from([b"", b"\xef\xbb\xbf", b"\xff\xfe", b"\x80"]))
def test_live_link_csv_mutated(csv_bytes, tmp_path_factory, edits, prefix):
    from diffcap.performer.arkit_csv import read_csv

    data, names = csv_bytes
    p = tmp_path_factory.mktemp("m") / "take.csv"
    p.write_bytes(prefix + _mutate(data, edits))
    _ok_or_one_line(read_csv, p, names)


@QUICK
@given(st.binary(max_size=400))
def test_live_link_csv_random_bytes(tmp_path_factory, data):
    from diffcap.performer.arkit_csv import ARKIT_SHAPES, read_csv

    p = tmp_path_factory.mktemp("r") / "take.csv"
    p.write_bytes(data)
    _ok_or_one_line(read_csv, p, ARKIT_SHAPES)


def test_live_link_csv_with_bom_and_utf16_reads_as_utf8(csv_bytes, tmp_path):
    from diffcap.core.errors import InputError
    from diffcap.performer.arkit_csv import read_csv

    data, names = csv_bytes
    plain = read_csv(_write(tmp_path / "a.csv", data), names)
    for name, raw in (("bom.csv", b"\xef\xbb\xbf" + data), ("u16.csv", data.decode().encode("utf-16"))):
        got = read_csv(_write(tmp_path / name, raw), names)
        assert np.array_equal(got.key_weights, plain.key_weights) and np.array_equal(got.key_times, plain.key_times)
    with pytest.raises(InputError, match=r"line 1: byte 0xe9 is not UTF-8"):
        read_csv(_write(tmp_path / "latin1.csv", "Timecode\u00e9,".encode("latin-1") + data), names)


def _write(p, data: bytes):
    p.write_bytes(data)
    return p


# ----------------------------------------------------------------------------- TOML and typed configs
TOML_TEXT = st.text(alphabet=st.sampled_from(list("abz_.=[]{}\"'#,0123456789 -+\n\tte\u00e9")), max_size=120)


@QUICK
@given(text=TOML_TEXT)
def test_toml_preset_random_text(tmp_path_factory, text):
    from diffcap.core.config import from_dict, load_preset
    from diffcap.performer.config import PerformerConfig

    p = tmp_path_factory.mktemp("t") / "p.toml"
    p.write_text(text, encoding="utf-8")
    data = _ok_or_one_line(load_preset, p, "synth")
    if isinstance(data, dict):
        _ok_or_one_line(from_dict, PerformerConfig, data)


SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8), st.lists(st.integers(-5, 5), max_size=3))


@QUICK
@given(data=st.dictionaries(st.sampled_from(["frames", "fit", "geomap_region", "geomap_size", "textures", "script",
                                              "identity", "csv_fps", "preview_size", "nonsense"]),
                            st.one_of(SCALARS, st.dictionaries(st.sampled_from(["size", "fps", "x"]), SCALARS,
                                                               max_size=2)), max_size=4))
def test_typed_config_random_values(data):
    from diffcap.capture.config import CaptureConfig
    from diffcap.core.config import from_dict
    from diffcap.performer.config import PerformerConfig
    from diffcap.recover.photometric.texels import MergeConfig

    for cls in (PerformerConfig, CaptureConfig, MergeConfig):
        _ok_or_one_line(from_dict, cls, data)


@QUICK
@given(text=st.text(max_size=40))
def test_set_override_and_frames_random_text(text):
    from diffcap.core.cliargs import parse_frame_count, parse_frames
    from diffcap.core.config import parse_override

    _ok_or_one_line(parse_override, text)
    r = _ok_or_one_line(parse_frames, text)
    if isinstance(r, list):
        assert r and r[0] >= 0 and r == list(range(r[0], r[-1] + 1))
    _ok_or_one_line(parse_frame_count, text, "synth performer")


def test_config_rejects_meaningless_values_with_the_key_named():
    from diffcap.core.config import from_dict
    from diffcap.core.errors import ConfigError
    from diffcap.performer.config import PerformerConfig
    from diffcap.recover.photometric.texels import MergeConfig

    for size in (0, 7, -16, 15, 16385):
        with pytest.raises(ConfigError, match=f"size must lie in 16..16384 texels, got {size}"):
            from_dict(MergeConfig, {"size": size}, "eval/photometric_head.merge")
    assert from_dict(MergeConfig, {"size": 16}).size == 16
    with pytest.raises(ConfigError, match=r"config.fit: 'squash' is not one of 'compress', 'truncate'"):
        from_dict(PerformerConfig, {"fit": "squash"})
    with pytest.raises(ConfigError, match="frames must be >= 1"):
        from_dict(PerformerConfig, {"frames": 0})


# ----------------------------------------------------------------------------- EXR, calibration, checkpoints
@pytest.fixture(scope="module")
def small_files(tmp_path_factory):
    import torch

    from diffcap.core import exr
    from diffcap.core.checkpoint import save_checkpoint
    from diffcap.stage.cameras import write_calibration
    from diffcap.stage.dome import load_dome

    root = tmp_path_factory.mktemp("files")
    exr.write_exr(root / "a.exr", {"rgb": np.random.default_rng(1).random((8, 6, 3), dtype=np.float32)})
    write_calibration([c.scaled(1 / 64) for c in load_dome("fastage_small").cameras[:2]], root / "calibration.yml")
    save_checkpoint(root / "c.pt", {"format": "test/1", "w": torch.arange(6.0), "args": {"n": 3, "s": "x"}})
    return {k: (root / n).read_bytes() for k, n in (("exr", "a.exr"), ("cal", "calibration.yml"), ("ck", "c.pt"))}


@QUICK
@given(edits=EDITS)
def test_exr_header_mutated(small_files, tmp_path_factory, edits):
    from diffcap.core import exr

    data = small_files["exr"]
    cut = min(len(data), 400)  # the header and the offset table
    p = tmp_path_factory.mktemp("e") / "a.exr"
    p.write_bytes(_mutate(data[:cut], edits) + data[cut:])
    _ok_or_one_line(exr.read_exr, p)
    _ok_or_one_line(exr.read_metadata, p)


def _reader(kind):
    from diffcap.core.checkpoint import load_checkpoint
    from diffcap.stage.cameras import read_calibration

    return {"cal": (read_calibration, "calibration.yml"), "ck": (load_checkpoint, "c.pt")}[kind]


@pytest.mark.parametrize("kind", ["cal", "ck"])
@QUICK
@given(edits=EDITS)
def test_calibration_and_checkpoint_mutated(small_files, tmp_path_factory, kind, edits):
    read, name = _reader(kind)
    p = tmp_path_factory.mktemp(kind) / name
    p.write_bytes(_mutate(small_files[kind], edits))
    _ok_or_one_line(read, p)


class _Payload:
    """Unpickling this runs code: it creates the file named ``path``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_pickled_foreign_object_is_refused_and_runs_nothing(tmp_path):
    import torch

    from diffcap.core.checkpoint import load_checkpoint
    from diffcap.core.errors import InputError

    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"model_args": _Payload(marker), "w": torch.zeros(2)}, evil)
    with pytest.raises(InputError, match=r"evil.pt: refused to load: it holds Python objects other than tensors"):
        load_checkpoint(evil)
    assert not marker.exists()
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps(_Payload(marker), protocol=2))
    with pytest.raises(InputError):
        load_checkpoint(plain)
    assert not marker.exists()


def test_calibration_with_non_utf8_text_is_one_input_error(tmp_path):
    """A camera-name string whose bytes are not UTF-8 (found by the mutation test above) is an
    InputError naming the file, not a UnicodeDecodeError."""
    from diffcap.core.errors import InputError
    from diffcap.stage.cameras import read_calibration

    p = tmp_path / "calibration.yml"
    p.write_bytes(b'%YAML 1.2\n---\ncamera_count: 2\ncameras: "mv00,\x80v01"\nmv00:\n   kind: machine_vision\n')
    with pytest.raises(InputError, match="not UTF-8"):
        read_calibration(p)


def test_calibration_with_a_misspelt_matrix_key_is_one_input_error(tmp_path):
    """A matrix node whose ``cols`` key is misspelt: a fuzz of this file (seed 1, one process
    reading mutation after mutation) aborted the process under OpenCV's FileStorage reader
    (``malloc(): invalid size``) within seconds, the last file read having this edit in camera
    mv01's ``t``; in a fresh process that one file gives OpenCV's assertion error, so the heap
    damage shows at a later allocation. The reader is PyYAML's safe loader now and names the entry."""
    from diffcap.core.errors import InputError
    from diffcap.stage.cameras import read_calibration, write_calibration
    from diffcap.stage.dome import load_dome

    p = tmp_path / "calibration.yml"
    write_calibration([c.scaled(1 / 64) for c in load_dome("fastage_small").cameras[:2]], p)
    text = p.read_text()
    i = text.index("cols:", text.index("mv01:"))
    p.write_text(text[:i] + "ceols:" + text[i + 5:])
    with pytest.raises(InputError, match=r"camera 'mv01' is malformed \((K|dist|R|t): no cols\)"):
        read_calibration(p)


def test_calibration_written_by_opencv_reads_back_exactly(tmp_path):
    from diffcap.stage.cameras import read_calibration, write_calibration
    from diffcap.stage.dome import load_dome

    cams = load_dome("fastage_small").cameras
    got = read_calibration(write_calibration(cams, tmp_path / "calibration.yml"))
    assert [c.name for c in got] == [c.name for c in cams]
    for a, b in zip(cams, got):
        assert (a.kind, a.width, a.height, a.fps, a.bit_depth, a.polarizer_deg) == (b.kind, b.width, b.height, b.fps, b.bit_depth, b.polarizer_deg)
        for k in ("K", "dist", "R", "t"):
            assert np.array_equal(getattr(a, k), getattr(b, k)), k
