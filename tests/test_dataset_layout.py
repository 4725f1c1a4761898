"""Training-set layout: writer/reader round trip and clear errors on bad sets."""
import json

import numpy as np
import pytest

from diffcap.core.errors import InputError
from diffcap.dataset.layout import Camera, PointLight, TrainingSet, TrainingSetWriter
from diffcap.dataset.toy import ToyPerformer


def _write(tmp_path, n=4, views=("a", "b")):
    run = ToyPerformer(n_frames=n, segment_length=2, grid=9, texture_size=64)
    w = TrainingSetWriter(tmp_path, "ground_truth", list(views), crop_size=16, geometry_size=8, texture_size=16)
    g, m = run.geometry_map(None, with_mask=True, size=8)
    w.set_neutral(run.neutral_maps(), run.neutral_mesh(), g, m)
    w.set_lights([PointLight((0, 0, 1), (1, 1, 1))])
    rng = np.random.default_rng(0)
    truth = {}
    for f in range(n):
        crops = {v: rng.uniform(0, 1, (16, 16, 3)).astype(np.float32) for v in views}
        masks = {v: (rng.uniform(0, 1, (16, 16)) > 0.5).astype(np.float32) for v in views}
        G, Gm = run.geometry_map(f, with_mask=True, size=8)
        R, t = run.pose(f)
        tex = (rng.uniform(0, 1, (16, 16, 3)).astype(np.float32), np.tile(np.float32([0, 0, 1]), (16, 16, 1)),
               rng.uniform(0, 1, (16, 16)).astype(np.float32))
        cam = Camera.pinhole(np.diag([20.0, 20.0, 1.0]), R, t, 16, 16)
        w.add_frame(f, f / 24, f"s{f // 2}", crops=crops, masks=masks, geometry=G, geometry_mask=Gm, R=R, t=t,
                    textures=tex, cameras={v: cam for v in views})
        truth[f] = (crops, masks, G, R, t, tex)
    w.close(test_segments=["s1"])
    return truth


def test_round_trip(tmp_path):
    truth = _write(tmp_path)
    ts = TrainingSet.open(tmp_path)
    assert ts.source == "ground_truth" and ts.views == ["a", "b"]
    assert ts.split_ids("train") == [0, 1] and ts.split_ids("test") == [2, 3]
    assert not set(ts.split_ids("train")) & set(ts.split_ids("test"))
    for f, (crops, masks, G, R, t, tex) in truth.items():
        rgb, m = ts.crop(f, "b")
        np.testing.assert_array_equal(rgb, crops["b"])  # float32 stored exactly
        np.testing.assert_array_equal(m, masks["b"])  # 0/1 exact in half
        np.testing.assert_array_equal(ts.geometry(f)[0], G)
        Rr, tr = ts.pose(f)
        np.testing.assert_allclose(Rr, R, atol=1e-15)
        np.testing.assert_allclose(tr, t, atol=1e-15)
        stack = ts.textures(f)
        assert stack.shape == (16, 16, 7)
        np.testing.assert_allclose(stack[..., :3], tex[0], atol=1e-3)  # half precision
        np.testing.assert_allclose(stack[..., 6], tex[2], atol=1e-3)
        assert ts.cameras(f)["a"].K[0, 0] == 20.0
    assert ts.template_mesh().n_vertices == 81
    assert ts.lights()[0].position == (0.0, 0.0, 1.0)
    assert ts.neutral_maps().albedo.shape == (64, 64, 3)


def test_missing_file_named(tmp_path):
    _write(tmp_path)
    (tmp_path / "frames" / "f0002" / "geometry.exr").unlink()
    with pytest.raises(InputError, match="frames/f0002/geometry.exr"):
        TrainingSet.open(tmp_path)


def test_split_overlap_refused(tmp_path):
    _write(tmp_path)
    p = tmp_path / "index.json"
    d = json.loads(p.read_text())
    d["split"]["train"].append("s1")
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="both train and test"):
        TrainingSet.open(tmp_path)


def test_wrong_size_and_nan_refused(tmp_path):
    _write(tmp_path)
    from diffcap.core import exr

    ts = TrainingSet.open(tmp_path)
    bad = tmp_path / "frames" / "f0001" / "geometry.exr"
    exr.write_exr(bad, {"P": np.zeros((4, 4, 3), np.float32), "mask": np.ones((4, 4), np.float32)}, components={"P": "XYZ"})
    with pytest.raises(InputError, match="expected 8x8"):
        ts.geometry(1)
    g = np.zeros((8, 8, 3), np.float32)
    g[2, 2, 0] = np.nan
    exr.write_exr(bad, {"P": g, "mask": np.ones((8, 8), np.float32)}, components={"P": "XYZ"})
    with pytest.raises(InputError, match="NaN"):
        ts.geometry(1)


def test_writer_rejects_bad_frames(tmp_path):
    w = TrainingSetWriter(tmp_path, "recovered", ["a"], crop_size=8, geometry_size=8, texture_size=8)
    z3 = np.zeros((8, 8, 3), np.float32)
    z1 = np.zeros((8, 8), np.float32)
    with pytest.raises(InputError, match="no crop/mask for view"):
        w.add_frame(0, 0.0, "s", crops={}, masks={}, geometry=z3, geometry_mask=z1, R=np.eye(3), t=np.zeros(3),
                    textures=(z3, z3, z1))
    with pytest.raises(InputError, match=r"crop: shape \(4, 4, 3\)"):
        w.add_frame(0, 0.0, "s", crops={"a": np.zeros((4, 4, 3))}, masks={"a": z1}, geometry=z3, geometry_mask=z1,
                    R=np.eye(3), t=np.zeros(3), textures=(z3, z3, z1))
    with pytest.raises(InputError, match="set_neutral"):
        w.close(["s"])
    assert not (tmp_path / "index.json").exists()
    with pytest.raises(InputError, match="source"):
        TrainingSetWriter(tmp_path, "guessed", ["a"])


def test_lights_round_trip_dome_and_old_files(tmp_path):
    """lights.json holds the renderer's LightSpec records; dome lights carry the dome (dome.toml);
    a set from before the format's name (``point_lights``) reads as point lights; bad files are named."""
    from diffcap.stage.dome import load_dome
    from diffcap.stage.lighting import LightSpec

    _write(tmp_path)
    ts = TrainingSet.open(tmp_path)
    assert ts.lights() == [LightSpec("point", position=(0.0, 0.0, 1.0), intensity=(1.0, 1.0, 1.0))]
    assert ts.dome() is None
    dome = load_dome("fastage")
    lights = [LightSpec("dome", pattern="full", group="both"), LightSpec("olat", led=7, scale=0.5)]
    w = TrainingSetWriter(tmp_path, "ground_truth", ["a"])
    w.set_lights(lights, dome)
    assert ts.lights() == lights
    assert ts.dome().config == dome.config and ts.dome().n_leds == dome.n_leds
    with pytest.raises(InputError, match="need the dome"):
        w.set_lights(lights)
    with pytest.raises(InputError, match="envmap"):
        w.set_lights([LightSpec("envmap", path="x.exr")])
    p = tmp_path / "lights.json"
    p.write_text(json.dumps({"point_lights": [{"position": [0, 1, 2], "intensity": [3, 3, 3]}]}))
    assert ts.lights() == [LightSpec("point", position=(0.0, 1.0, 2.0), intensity=(3.0, 3.0, 3.0))]
    p.write_text(json.dumps({"format": "diffcap.crop_lights", "lights": [{"kind": "dome", "pattern": 3}]}))
    with pytest.raises(InputError, match="lights.json light 0.pattern"):
        ts.lights()
    (tmp_path / "dome.toml").unlink()
    p.write_text(json.dumps({"format": "diffcap.crop_lights", "lights": [{"kind": "dome"}]}))
    with pytest.raises(InputError, match="no dome.toml"):
        ts.lights()
