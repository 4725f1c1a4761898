"""Core I/O: EXR round trips and bad-file errors, atomic writes, configs, CLI error handling."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diffcap.core import config as cfgmod
from diffcap.core.atomic import atomic_path, clean_temporaries
from diffcap.core.errors import ConfigError, InputError
from diffcap.core.exr import layer, read_exr, read_layers, read_metadata, write_exr
from diffcap.core.preview import linear_to_srgb8


def test_exr_round_trip_float_half_uint(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.random((7, 9, 3), dtype=np.float32) * 10
    n = rng.standard_normal((7, 9, 3)).astype(np.float32)
    ids = rng.integers(0, 2**31, (7, 9)).astype(np.uint32)
    p = write_exr(tmp_path / "a.exr", {"rgb": rgb, "n": n, "id": ids, "depth": rgb[..., 1]},
                  half=["n"], components={"n": "XYZ"}, metadata={"frame": 3})
    ch = read_exr(p)
    assert sorted(ch) == ["depth", "id", "n.X", "n.Y", "n.Z", "rgb.B", "rgb.G", "rgb.R"]
    assert ch["rgb.R"].dtype == np.float32 and ch["n.X"].dtype == np.float16 and ch["id"].dtype == np.uint32
    np.testing.assert_array_equal(layer(ch, "rgb"), rgb)          # float32 exact
    np.testing.assert_array_equal(ch["id"], ids)                   # uint32 exact
    np.testing.assert_array_equal(ch["depth"], rgb[..., 1])        # strided input written correctly
    # half: relative error below 2^-11 of the magnitude (plus subnormal floor)
    assert np.all(np.abs(layer(ch, "n") - n) <= np.abs(n) * 2.0**-11 + 1e-7)
    assert read_metadata(p) == {"frame": 3}


def test_exr_read_only_some_layers(tmp_path):
    """``only`` returns (and checks) just the layers asked for; the bytes written do not depend on
    OpenEXR's thread count (compression runs per scanline block)."""
    import OpenEXR

    from diffcap.core import exr

    rng = np.random.default_rng(1)
    rgb = rng.random((40, 33, 3), dtype=np.float32)
    rad = rgb * 2
    rad[3, 4, 1] = np.nan  # an unread layer's NaN does not fail a read of the other layer
    p = write_exr(tmp_path / "s.exr", {"rgb": rgb, "radiance": rad, "": rgb[..., :1] + 1})
    ch = read_exr(p, only=["rgb"])
    assert sorted(ch) == ["rgb.B", "rgb.G", "rgb.R"]
    np.testing.assert_array_equal(read_layers(p, {"rgb": "RGB"})["rgb"], rgb)
    assert sorted(read_exr(p, only=[""])) == ["Y"]
    with pytest.raises(InputError, match="radiance.G holds 1 NaN"):
        read_layers(p, ["radiance"])
    data = p.read_bytes()
    for n in (1, 3):
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                          {f"rgb.{c}": np.ascontiguousarray(rgb[..., i]) for i, c in enumerate("RGB")}, num_threads=n) as f:
            f.write(str(tmp_path / f"t{n}.exr"))
    assert (tmp_path / "t1.exr").read_bytes() == (tmp_path / "t3.exr").read_bytes()
    assert exr.THREADS >= 1 and len(data) > 0


def test_exr_rgb_layers_read_interleaved_as_channel_by_channel(tmp_path):
    """read_layers fills RGB(A) layers interleaved (OpenEXR's grouped read) and everything else
    channel by channel: both give what layer() stacks from read_exr, value for value and dtype."""
    from diffcap.core import exr

    rng = np.random.default_rng(4)
    H, W = 6, 11
    layers = {"rgb": rng.random((H, W, 3), dtype=np.float32), "rgba": rng.random((H, W, 4), dtype=np.float32),
              "h": rng.random((H, W, 3), dtype=np.float32), "n": rng.standard_normal((H, W, 3)).astype(np.float32),
              "depth": rng.random((H, W), dtype=np.float32), "": rng.random((H, W, 3), dtype=np.float32)}
    p = write_exr(tmp_path / "m.exr", layers, half=["h"], components={"n": "XYZ"})
    ch = read_exr(p)
    asks = [["rgb"], ["rgb", "rgba", "h"], {"rgb": "RGB"}, {"rgba": "RGB"}, ["n"], ["rgb", "depth"]]
    fast = [exr._read_interleaved(p, dict(a) if isinstance(a, dict) else dict.fromkeys(a), False) is not None for a in asks]
    assert fast == [True, True, True, False, False, False]  # the grouped read where it applies, else none
    for a in asks:
        got = read_layers(p, a)
        for n, c in (a.items() if isinstance(a, dict) else ((n, None) for n in a)):
            want = layer(ch, n, c)
            assert got[n].dtype == want.dtype == np.float32 and got[n].flags.c_contiguous
            np.testing.assert_array_equal(got[n], want)
    bad = layers["rgb"].copy()
    bad[2, 3, 1] = np.inf
    write_exr(tmp_path / "inf.exr", {"rgb": bad})
    with pytest.raises(InputError, match="channel rgb.G holds 1 NaN/Inf"):
        read_layers(tmp_path / "inf.exr", ["rgb"])
    write_exr(tmp_path / "two.exr", {"z": bad, "a": bad, "rgb": layers["rgb"], "rgb.Z": bad[..., 1]})
    with pytest.raises(InputError, match="channel a.G holds 1 NaN/Inf"):  # the first in channel order, as before
        read_layers(tmp_path / "two.exr", ["z", "a"])
    with pytest.raises(InputError, match=r"channel rgb.Z holds 1 NaN/Inf"):  # channels beside a layer's RGB
        read_layers(tmp_path / "two.exr", ["rgb"])
    assert np.isinf(read_layers(tmp_path / "inf.exr", ["rgb"], allow_nonfinite=True)["rgb"][2, 3, 1])


def test_exr_compressions_are_lossless(tmp_path):
    """Every offered compression reads back the same values; an unknown one is refused (and the
    photometric config refuses it up front)."""
    from diffcap.core.exr import COMPRESSION
    from diffcap.recover.photometric.pipeline import PhotometricConfig

    rng = np.random.default_rng(2)
    a = rng.random((37, 21, 3), dtype=np.float32)
    a[5:20] = 0
    for c in COMPRESSION:
        p = write_exr(tmp_path / f"{c}.exr", {"a": a, "h": a[..., 0]}, half=["h"], compression=c)
        ch = read_exr(p)
        np.testing.assert_array_equal(layer(ch, "a"), a)
        np.testing.assert_array_equal(ch["h"], a[..., 0].astype(np.float16))
    with pytest.raises(ValueError, match="compression"):
        write_exr(tmp_path / "x.exr", {"a": a}, compression="jpeg")
    assert not (tmp_path / "x.exr").exists()
    with pytest.raises(ValueError, match="compression"):
        PhotometricConfig(compression="zstd")


def test_exr_non_contiguous_view_is_written_correctly(tmp_path):
    base = np.arange(5 * 6 * 4, dtype=np.float32).reshape(5, 6, 4)
    view = base[:, ::2, 1]  # non-contiguous
    write_exr(tmp_path / "v.exr", {"v": view})
    np.testing.assert_array_equal(read_exr(tmp_path / "v.exr")["v"], view)


def test_exr_bad_files(tmp_path):
    good = write_exr(tmp_path / "g.exr", {"rgb": np.ones((4, 4, 3), np.float32)})
    data = good.read_bytes()
    (tmp_path / "trunc.exr").write_bytes(data[: len(data) // 3])
    (tmp_path / "junk.exr").write_bytes(b"not an exr at all" * 10)
    with pytest.raises(InputError, match="trunc.exr: corrupt or truncated"):
        read_exr(tmp_path / "trunc.exr")
    with pytest.raises(InputError, match="junk.exr: corrupt or truncated"):
        read_exr(tmp_path / "junk.exr")
    with pytest.raises(InputError, match="not found"):
        read_exr(tmp_path / "missing.exr")
    with pytest.raises(InputError, match=r"missing EXR channel\(s\) normal"):
        read_exr(good, expect=["rgb", "normal"])
    with pytest.raises(InputError, match="is 4x4, expected 8x8"):
        read_layers(good, ["rgb"], shape=(8, 8))
    bad = np.ones((4, 4, 3), np.float32)
    bad[1, 2, 0] = np.nan
    write_exr(tmp_path / "nan.exr", {"rgb": bad})
    with pytest.raises(InputError, match="channel rgb.R holds 1 NaN/Inf"):
        read_exr(tmp_path / "nan.exr")
    assert np.isnan(read_exr(tmp_path / "nan.exr", allow_nonfinite=True)["rgb.R"][1, 2])


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.exr"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("killed")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    (tmp_path / ".x.abc.tmp.exr").write_bytes(b"left by SIGKILL")
    assert clean_temporaries(tmp_path) == 1


def test_srgb_preview_transfer():
    # sRGB OETF: 0.0031308 linear is the knee; 0.5 linear -> 0.7354 -> 188
    out = linear_to_srgb8(np.array([0.0, 0.0031308, 0.18, 0.5, 1.0, 2.0]))
    assert out.tolist() == [0, 10, 118, 188, 255, 255]


@dataclasses.dataclass(frozen=True)
class _Cfg:
    a: int = 1
    b: tuple[float, ...] = (1.0,)
    c: str | None = None


def test_titled_grid_places_tiles_and_captions():
    from diffcap.core.preview import titled_grid

    colours = [np.array([10 + i, 200, 50], np.uint8) for i in range(6)]  # not a grey: no caption pixel matches
    tiles = [np.broadcast_to(c, (32, 32, 3)).copy() for c in colours]
    g = titled_grid(tiles, 3, ["a", "b", "c"], ["row one", "row two"], "a title")
    assert g.dtype == np.uint8 and g.ndim == 3

    def where(c):
        return np.nonzero((g == c).all(-1))

    # tiles enlarged by 5 (to >= 160 px), in row-major order
    for i, c in enumerate(colours):
        r, x = where(c)
        assert r.max() - r.min() + 1 == 160 and x.max() - x.min() + 1 == 160 and len(r) == 160 * 160
    r0, x0 = where(colours[0])
    r1, x1 = where(colours[1])
    r3, x3 = where(colours[3])
    assert x1.min() > x0.max() and r1.min() == r0.min() and r3.min() > r0.max() and x3.min() == x0.min()
    assert (g[:r0.min()] > 200).any()  # the title and column captions are drawn above the tiles
    assert (g[r0.min():, :x0.min()] > 200).any()  # and the row captions left of them
    g2 = titled_grid(tiles, 3, ["a", "b", "c"], ["row one", "row two"], "a title", tile_titles=["k00", "", "k02"])
    r0, x0 = np.nonzero((g2 == colours[0]).all(-1))
    corner = g2[r0.min():r0.min() + 16, x0.min():x0.min() + 40]
    assert (corner > 200).all(-1).any() and (corner == 0).all(-1).any()  # white label on its dark strip
    r1, x1 = np.nonzero((g2 == colours[1]).all(-1))
    assert len(r1) == 160 * 160  # an empty label leaves its tile whole
    with pytest.raises(ValueError, match="no images"):
        titled_grid([], 3, [], [], "t")


def test_config_errors_name_the_key(tmp_path):
    assert cfgmod.from_dict(_Cfg, {"a": 3, "b": [2, 3]}) == _Cfg(3, (2.0, 3.0))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) zz"):
        cfgmod.from_dict(_Cfg, {"zz": 1})
    with pytest.raises(ConfigError, match=r"config.a: expected an integer"):
        cfgmod.from_dict(_Cfg, {"a": "three"})
    (tmp_path / "bad.toml").write_text("a = [1,\n")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        cfgmod.load_toml(tmp_path / "bad.toml")
    assert cfgmod.parse_override("lights.radius=2.5") == {"lights": {"radius": 2.5}}


def test_cli_bad_input_is_one_line_and_nonzero(capsys):
    from diffcap.cli import main

    rc = main(["stage", "describe", "no_such_preset"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("diffcap: error: preset 'no_such_preset' not found")


def test_frame_folder_names(tmp_path):
    from diffcap.core.frames import frame_dir, frame_name, frame_rel, list_frames, parse_frame_name

    assert frame_name(12) == "f0012" and frame_name(12345) == "f12345" and frame_rel(3) == "frames/f0003"
    assert frame_dir(tmp_path, 7) == tmp_path / "frames" / "f0007"
    assert parse_frame_name("f0012") == 12 and parse_frame_name("000012") is None and parse_frame_name("f12") is None
    for f in (3, 1, 12):
        frame_dir(tmp_path, f).mkdir(parents=True)
    (frame_dir(tmp_path, 12) / "maps.exr").write_bytes(b"")
    (tmp_path / "frames" / "notes").mkdir()
    assert list_frames(tmp_path) == [1, 3, 12] and list_frames(tmp_path, "maps.exr") == [12]
    with pytest.raises(ValueError):
        frame_name(-1)


def test_recovered_maps_round_trip(tmp_path):
    from diffcap.recover import mapfiles

    rng = np.random.default_rng(0)
    layers = {"albedo": rng.random((8, 8, 3), dtype=np.float32), "specular": rng.random((8, 8), dtype=np.float32),
              "normal_tangent": rng.random((8, 8, 3), dtype=np.float32)}
    mapfiles.write_maps(tmp_path, 2, layers, neutral_frame=0)
    back = mapfiles.read_maps(tmp_path, 2)
    assert set(back) == set(layers) and all(np.array_equal(back[k], v) for k, v in layers.items())
    assert mapfiles.map_frames(tmp_path) == [2]
    with pytest.raises(InputError, match=r"f0002/maps.exr: missing layer\(s\) weight"):
        mapfiles.read_maps(tmp_path, 2, require=("albedo", "weight"))
    with pytest.raises(InputError, match="f0003/maps.exr: missing"):
        mapfiles.read_maps(tmp_path, 3)
    with pytest.raises(ValueError, match="unknown layer"):
        mapfiles.write_maps(tmp_path, 2, {"albedo_typo": layers["albedo"]})


def test_exr_data_window_reads_back_as_the_whole_image(tmp_path):
    """Layers written as a window of a larger image (the EXR data window inside its display
    window) read back at the display size, zero outside the window, by both read paths."""
    import OpenEXR

    rng = np.random.default_rng(3)
    rgb = rng.random((5, 7, 3)).astype(np.float32)
    m = rng.random((5, 7)).astype(np.float32)
    p = write_exr(tmp_path / "w.exr", {"rgb": rgb, "mask": m}, origin=(4, 2), display_size=(16, 9))
    with OpenEXR.File(str(p), header_only=True) as f:
        lo, hi = f.header()["dataWindow"]
        dlo, dhi = f.header()["displayWindow"]
    assert (tuple(lo), tuple(hi), tuple(dlo), tuple(dhi)) == ((4, 2), (10, 6), (0, 0), (15, 8))
    full = np.zeros((9, 16, 3), np.float32)
    full[2:7, 4:11] = rgb
    ch = read_exr(p)
    np.testing.assert_array_equal(layer(ch, "rgb", "RGB"), full)
    np.testing.assert_array_equal(ch["mask"][2:7, 4:11], m)
    outside = np.ones((9, 16), bool)
    outside[2:7, 4:11] = False
    assert ch["mask"].shape == (9, 16) and not ch["mask"][outside].any()
    np.testing.assert_array_equal(read_layers(p, ["rgb"])["rgb"], full)  # the interleaved path
    with pytest.raises(ValueError, match="not inside"):
        write_exr(tmp_path / "x.exr", {"rgb": rgb}, origin=(10, 2), display_size=(16, 9))
    assert not (tmp_path / "x.exr").exists()
    with pytest.raises(ValueError, match="needs the display_size"):
        write_exr(tmp_path / "x.exr", {"rgb": rgb}, origin=(4, 2))
