"""Applications (Sec. 6) on a tiny trained asset: video-driven asset, editing, retargeting.

One toy training set and one tiny checkpoint (the shortened schedule of test_asset_train) are
shared by every test here. Footage is rendered by diffcap (Mitsuba) with a known camera, so the
geometry truth of every frame is known.
"""
from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest
import torch

from diffcap.cli import main

SHORT = ["schedule.stage1_steps=200", "schedule.stage2_steps=50", "schedule.stage3_steps=100",
         "schedule.eval_interval=100"]
RUN = dict(n_frames=40, segment_length=4, seed=3)


@pytest.fixture(scope="session")
def app_set(tmp_path_factory, mi_rgb):
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.toy import ToyPerformer

    out = tmp_path_factory.mktemp("app_set")
    build_from_truth(ToyPerformer(**RUN), out, BuildConfig(spp=4))
    return out


@pytest.fixture(scope="session")
def app_ckpt(app_set, tmp_path_factory):
    from diffcap.asset.train import load_config, train

    out = tmp_path_factory.mktemp("app_run")
    train(load_config("tiny", SHORT), app_set, out)
    return out / "last.pt"


@pytest.fixture(scope="session")
def footage(tmp_path_factory, mi_rgb):
    """12 held-out frames of the training performer, filmed by a fixed camera (lossless AVI)."""
    from diffcap.dataset import crops
    from diffcap.dataset.toy import ToyPerformer
    from diffcap.testing.footage import render_footage

    run = ToyPerformer(**RUN)
    cam = crops.look_at_camera(np.array([0.03, 0.02, 0.6]), np.array([0.0, 0.0, 0.05]), 40.0, 160)
    frames = list(range(28, 40))
    path = render_footage(run, tmp_path_factory.mktemp("footage") / "clip.avi", cam, frames, spp=8)
    truth = np.stack([run.head_mesh(f).positions for f in frames])
    return path, truth, run


def _glb_json(path):
    data = path.read_bytes()
    magic, version, total = struct.unpack("<III", data[:12])
    n, kind = struct.unpack("<II", data[12:20])
    assert (magic, version, total, kind) == (0x46546C67, 2, len(data), 0x4E4F534A)
    return json.loads(data[20:20 + n])


def test_video_round_trip_exports_load_back(app_ckpt, footage, tmp_path, capsys):
    import trimesh

    from diffcap.apps.predict import Asset
    from diffcap.core import exr

    path, truth, run = footage
    out = tmp_path / "video"
    assert main(["apply", "video", str(app_ckpt), str(path), "--out", str(out), "--set", "view.spp=4",
                 "--set", "view.size=96"]) == 0
    assert "12 frame(s) (known_camera crops)" in capsys.readouterr().out
    asset = Asset.load(app_ckpt)
    tm = asset.template
    n_split = len(tm.render_arrays()[0])
    frames = sorted((out / "frames").iterdir())
    assert len(frames) == 12
    V = []
    for d in frames:
        ply = trimesh.load(d / "mesh.ply", process=False)
        obj = trimesh.load(d / "mesh.obj", process=False)
        assert ply.vertices.shape == (tm.n_vertices, 3) and obj.vertices.shape == (n_split, 3)
        assert obj.visual.uv.shape == (n_split, 2)
        assert np.array_equal(ply.faces, tm.faces)
        V.append(np.asarray(ply.vertices))
    scene = trimesh.load(out / "sequence.glb")
    assert len(scene.geometry) == 12
    assert {g.vertices.shape for g in scene.geometry.values()} == {(n_split, 3)}
    g0 = scene.geometry["frame_000000"]
    assert np.allclose(np.sort(g0.vertices, 0), np.sort(V[0][tm.render_arrays()[4]], 0), atol=1e-6)
    js = _glb_json(out / "sequence.glb")
    anim = js["animations"][0]
    assert len(anim["channels"]) == 12 and {s["interpolation"] for s in anim["samplers"]} == {"STEP"}
    # decoded geometry is the performer's: closer to the truth than the neutral face is
    V = np.stack(V)
    err = np.sqrt(((V - truth) ** 2).sum(-1).mean()) * 1000
    base = np.sqrt(((run.neutral_mesh().positions[None] - truth) ** 2).sum(-1).mean()) * 1000
    assert err < 0.8 * base, (err, base)  # measured 4.4 mm vs 7.0 mm
    # full-resolution texture sets, wrinkle maps apart
    full = asset.neutral_full.shape[-1]
    tex = exr.read_layers(frames[0] / "textures.exr", {"albedo": "RGB", "normal": "XYZ", "specular": None, "roughness": None})
    wr = exr.read_layers(frames[0] / "wrinkles.exr", {"albedo": "RGB", "normal": "XYZ", "specular": None})
    assert tex["albedo"].shape == (full, full, 3) and wr["albedo"].shape == (full, full, 3)
    assert np.allclose(np.linalg.norm(tex["normal"], axis=-1), 1.0, atol=2e-3)
    n_alb = asset.neutral_full[:3].permute(1, 2, 0).numpy()
    assert np.abs(tex["albedo"] - (n_alb + wr["albedo"])).max() < 2e-3  # half precision
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    ok, f0 = cap.read()
    assert ok and f0.shape == (128, 3 * 128, 3)
    img = exr.read_layers(out / "render.exr", {"rgb": "RGB"})["rgb"]
    assert img.shape == (96, 96, 3) and np.isfinite(img).all() and (img.sum(-1) > 0).mean() > 0.1
    jit = json.loads((out / "jitter.json").read_text())
    assert jit["n_pairs"] == 11 and 0 < jit["rigid_rms_mm"] < jit["all_rms_mm"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and man["crop_method"] == "known_camera"


def test_smooth_boxes_fills_and_averages():
    from diffcap.apps.footage import smooth_boxes

    b = np.array([[10, 20, 30], [np.nan] * 3, [14, 24, 34], [16, 26, 36], [np.nan] * 3], float)
    s = smooth_boxes(b, 1)
    assert np.allclose(s[:, 0], [10, 12, 14, 16, 16])
    s3 = smooth_boxes(b, 3)
    assert np.allclose(s3[:, 0], [(10 + 10 + 12) / 3, 12, 14, (14 + 16 + 16) / 3, 16])


def _write_video(path, frames):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 24.0, frames[0].shape[1::-1])
    for f in frames:
        vw.write(f)
    vw.release()


def test_bad_input_one_line_exit_2(app_ckpt, footage, tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    noise = tmp_path / "noface.avi"
    ramp = np.broadcast_to(np.linspace(40, 200, 160, dtype=np.uint8)[None, :, None], (120, 160, 3))
    _write_video(noise, [np.ascontiguousarray(ramp) for _ in range(4)])  # a lit wall, no face
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    cases = [(["apply", "video", str(app_ckpt), str(bad)], "not a video OpenCV can read"),
             (["apply", "video", str(app_ckpt), str(noise)], "no face found"),
             (["apply", "video", str(other), str(footage[0])], "not a diffcap asset checkpoint"),
             (["apply", "retarget", str(other), "--driver", str(footage[0])], "not a diffcap asset checkpoint")]
    for k, (argv, msg) in enumerate(cases):
        assert main(argv + ["--out", str(tmp_path / f"o{k}")]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
    nouv = tmp_path / "nouv.obj"
    nouv.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    tex = tmp_path / "t.exr"
    assert main(["apply", "edit", str(app_ckpt), str(footage[0]), "--character", str(nouv), "--textures", str(tex),
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no UVs" in err and len(err.splitlines()) == 1


def _character(tmp_path, grid=None):
    """A stylized toy character: a wider face with a longer nose, painted albedo, bumpier normals."""
    from diffcap.apps import export
    from diffcap.core import exr
    from diffcap.dataset.toy import ToyPerformer

    run = ToyPerformer(**RUN) if grid is None else ToyPerformer(**RUN, grid=grid)
    m = run.neutral_mesh()
    P = m.positions * np.array([1.15, 1.0, 1.0], np.float32)
    P[:, 2] += 0.01 * np.exp(-(P[:, 0] ** 2 + P[:, 1] ** 2) / 2e-4)
    mesh = m.with_positions(P.astype(np.float32))
    export.write_obj(tmp_path / "char.obj", mesh)
    n = run.neutral_maps()
    alb = n.albedo * np.array([0.6, 0.9, 1.3], np.float32)
    alb[100:140, :, :] = (0.2, 0.6, 0.2)  # a painted stripe
    nrm = n.normal.copy()
    nrm[..., 0] += 0.2 * np.sin(np.arange(nrm.shape[1]) / 3.0)[None]
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    exr.write_exr(tmp_path / "char.exr", {"albedo": alb, "normal": nrm, "specular": n.specular * 1.5,
                                           "roughness": n.roughness * 0.5}, components={"normal": "XYZ"})
    return tmp_path / "char.obj", tmp_path / "char.exr"


def test_edit_preserves_offsets_and_adds_wrinkles(app_ckpt, footage, tmp_path):
    import trimesh

    from diffcap.apps.edit import Character, EditConfig, apply_edit, edited_textures, load_character_maps, load_character_mesh
    from diffcap.apps.predict import Asset
    from diffcap.apps.render import ViewConfig

    obj, tex = _character(tmp_path)
    char = Character(load_character_mesh(obj), load_character_maps(tex, 0.35))
    cfg = EditConfig(max_frames=4, renders=2, view=ViewConfig(size=64, spp=4))
    r = apply_edit(app_ckpt, footage[0], tmp_path / "edit", char, cfg)
    assert r.path == "topology"
    neutral = char.mesh.positions.astype(np.float64)
    # edited - edited neutral == predicted - neutral (float64 arithmetic; float32 files)
    assert np.abs((r.vertices - neutral[None]) - r.predicted_offsets).max() < 1e-12
    assert np.abs(r.predicted_offsets).max() > 1e-4  # the footage does move the face
    back = trimesh.load(tmp_path / "edit" / "frames" / "f0002" / "mesh.ply", process=False).vertices
    assert np.abs((back - neutral) - r.predicted_offsets[2]).max() < 2e-7
    asset = Asset.load(app_ckpt)
    W = asset.decode(asset.encode(asset.images(np.zeros((1, 32, 32, 3), np.float32))))[1][0]
    stack, wup = edited_textures(char.maps, W, asset)
    assert np.abs(stack[..., :3] - char.maps.albedo - wup[..., :3]).max() < 1e-6
    assert np.abs(stack[..., 6] - char.maps.specular - wup[..., 6]).max() < 1e-6
    assert (tmp_path / "edit" / "renders.png").is_file()
    assert len(trimesh.load(tmp_path / "edit" / "sequence.glb").geometry) == 4


def test_edit_uv_transfer_and_wrinkle_transfer_between_assets(app_ckpt, footage, tmp_path):
    from diffcap.apps.edit import Character, EditConfig, apply_edit, load_character_maps, load_character_mesh
    from diffcap.apps.render import ViewConfig

    obj, tex = _character(tmp_path, grid=17)  # another tessellation of the same UV layout
    char = Character(load_character_mesh(obj), load_character_maps(tex, 0.35))
    cfg = EditConfig(max_frames=3, renders=1, view=ViewConfig(size=48, spp=2), transfer_size=256)
    r = apply_edit(app_ckpt, footage[0], tmp_path / "uv", char, cfg)
    assert r.path == "uv" and r.vertices.shape == (3, 17 * 17, 3)
    assert np.abs(r.offsets).max() > 1e-4


def test_uv_transfer_reproduces_a_known_offset_field():
    """Grid-17 vertex (i, j) sits at the UV of grid-33 vertex (2i, 2j): through UV space it gets
    that vertex's offset, up to the bilinear sampling of the 256^2 offset map (measured 0.45 % of
    the largest offset for the toy's expression field; 0.22 % at 512^2)."""
    from diffcap.apps.edit import transfer_offsets
    from diffcap.dataset.toy import ToyPerformer

    a, b = ToyPerformer(grid=33), ToyPerformer(grid=17)
    tm = a.neutral_mesh()
    off = (a.head_mesh(5).positions - tm.positions).astype(np.float64)
    o = transfer_offsets(tm, off, b.neutral_mesh(), 256)
    k17 = np.arange(17 * 17)
    k33 = np.arange(33 * 33).reshape(33, 33)[::2, ::2].ravel()
    assert np.abs(o[k17] - off[k33]).max() < 0.01 * np.abs(off).max()
    assert np.array_equal(transfer_offsets(tm, off, tm, 256), off)  # same topology: vertex by vertex


def test_wrinkle_transfer_onto_own_neutral_is_inference(app_ckpt, footage, tmp_path):
    # wrinkle transfer onto an asset's own neutral reproduces the asset's own inference
    assert main(["apply", "edit", str(app_ckpt), str(footage[0]), "--character-asset", str(app_ckpt),
                 "--out", str(tmp_path / "self"), "--set", "max_frames=2", "--set", "renders=1",
                 "--set", "view.size=48", "--set", "view.spp=2"]) == 0
    assert main(["apply", "video", str(app_ckpt), str(footage[0]), "--out", str(tmp_path / "v"),
                 "--set", "max_frames=2", "--set", "view.size=48", "--set", "view.spp=2"]) == 0
    import trimesh

    a = trimesh.load(tmp_path / "self" / "frames" / "f0001" / "mesh.ply", process=False).vertices
    b = trimesh.load(tmp_path / "v" / "frames" / "f0001" / "mesh.ply", process=False).vertices
    assert np.abs(a - b).max() < 1e-6
    from diffcap.core import exr

    names = {"albedo": "RGB", "specular": None}
    ta = exr.read_layers(tmp_path / "self" / "frames" / "f0001" / "textures.exr", names)
    tb = exr.read_layers(tmp_path / "v" / "frames" / "f0001" / "textures.exr", names)
    assert max(np.abs(ta[k] - tb[k]).max() for k in names) < 2e-3  # HALF files


@pytest.fixture(scope="module")
def retargeted(app_ckpt, app_set, tmp_path_factory, mi_rgb):
    """A driver of another toy identity, under other lights and a phone-like camera, performs
    known weights; the target is the original performer with those weights. Fine-tuning (with
    the discriminator, the method's defaults) sees one driver clip, the score another clip of the
    same driver (bench_apps seed 0). Returns vertex RMSE (mm) vs the target: (neutral face,
    checkpoint as is, retargeted)."""
    from diffcap.apps.footage import face_crops, read_footage
    from diffcap.apps.retarget import RetargetConfig, predict_vertices, retarget, vertex_rmse_mm
    from diffcap.dataset.layout import PointLight
    from diffcap.dataset.toy import ToyPerformer, toy_positions
    from diffcap.testing.footage import phone_camera, render_footage

    tmp = tmp_path_factory.mktemp("retarget")
    drv = ToyPerformer(n_frames=48, segment_length=8, seed=11, identity=1)
    lights = [PointLight((-0.3, 0.4, 0.5), (0.45, 0.42, 0.38)), PointLight((0.4, -0.1, 0.4), (0.2, 0.22, 0.25))]
    ft = render_footage(drv, tmp / "ft.avi", phone_camera(), range(0, 32), lights, spp=8)
    ev = render_footage(drv, tmp / "ev.avi", phone_camera(), range(32, 48), lights, spp=8)
    truth = np.stack([toy_positions(drv.grid, drv.weights(f)).reshape(-1, 3) for f in range(32, 48)])
    crops = face_crops(read_footage(ev), 32)[0]
    neutral = vertex_rmse_mm(np.repeat(toy_positions(drv.grid, np.zeros(3)).reshape(1, -1, 3), len(truth), 0), truth)
    before = vertex_rmse_mm(predict_vertices(app_ckpt, crops), truth)
    p = retarget(app_ckpt, ft, tmp / "rt", RetargetConfig(finetune_steps=100, batch_size=4, refine_map_steps=50,
                                                         refine_steps=100), data=str(app_set))
    rows = (tmp / "rt" / "finetune.csv").read_text().splitlines()
    head = rows[0].split(",")
    assert head[0] == "step" and {"disc.bce", "anchor", "driver.rec"} <= set(head) and len(rows) == 1 + 11
    return neutral, before, vertex_rmse_mm(predict_vertices(p, crops), truth)


def test_grl_reverses_and_scales_the_gradient():
    from diffcap.apps.retarget import grl_schedule, reverse_grad

    x = torch.tensor([1.0, -2.0], requires_grad=True)
    y = reverse_grad(x, 0.25)
    assert torch.equal(y, x)
    (y * torch.tensor([3.0, 5.0])).sum().backward()
    assert torch.equal(x.grad, torch.tensor([-0.75, -1.25]))
    assert grl_schedule(0.0) == 0.0 and abs(grl_schedule(1.0) - (2 / (1 + np.exp(-10)) - 1)) < 1e-12
    assert all(grl_schedule(a) < grl_schedule(b) for a, b in [(0.0, 0.1), (0.1, 0.5), (0.5, 1.0)])


@pytest.mark.slow
def test_retargeted_driver_animates_the_performer(retargeted):
    """The retargeted result follows the driver's expressions: well below the neutral face's
    error (bench_apps seeds 0-2 measured 0.44-0.47 of it at e26b780, 0.58-0.70 before the trainer's
    stage 3 fine-tuned the expression VAE)."""
    neutral, _, after = retargeted
    assert after < 0.8 * neutral, (after, neutral)


@pytest.mark.slow
def test_retargeting_beats_no_finetuning(retargeted):
    """Fine-tuning with the discriminator (then the locked refinement) beats the checkpoint as
    is on the held-out driver clip. With the expression encoder reading standardised crops,
    bench_apps seeds 0-2 measured retargeted / as is = 0.931, 0.842, 0.923 (mean 0.899, sample
    std 0.049; seed 0 is this set-up; anchor 10 and adversarial 0.03 chosen on seeds 1 and 2).
    Before that encoder change, with anchor 1 and adversarial 0.01: 0.684, 0.816, 0.867. The
    bound 0.95 lies above the worst seed of both, but now inside mean + 2 std (0.997): this seed
    passes by 0.019. The run is deterministic here (bench_apps reproduced it to the digit), so
    a failure means the code or the numerics (another thread count or machine) changed."""
    _, before, after = retargeted
    assert after < 0.95 * before, (after, before)


def test_exported_roughness_is_the_assets_neutral_map(app_ckpt, app_set, footage, tmp_path):
    """The asset decodes no roughness: exports and renders take the training set's neutral
    roughness map, which the checkpoint carries (older checkpoints: read from the training set
    their run folder names)."""
    from diffcap.apps.predict import Asset
    from diffcap.core import exr
    from diffcap.dataset.layout import TrainingSet

    set_rough = TrainingSet.open(app_set).neutral_maps().roughness
    ck = torch.load(app_ckpt, weights_only=False)
    assert np.array_equal(ck["neutral_roughness"].float().numpy(), set_rough.astype(np.float16).astype(np.float32))
    # a map no constant matches, carried by the checkpoint into textures.exr
    H, W = set_rough.shape
    ramp = np.linspace(0.1, 0.6, W, dtype=np.float32)[None].repeat(H, 0) + np.linspace(0, 0.2, H, dtype=np.float32)[:, None]
    ck["neutral_roughness"] = torch.from_numpy(ramp).half()
    (tmp_path / "ramp").mkdir()
    torch.save(ck, tmp_path / "ramp" / "last.pt")
    out = tmp_path / "v"
    assert main(["apply", "video", str(tmp_path / "ramp" / "last.pt"), str(footage[0]), "--out", str(out),
                 "--set", "max_frames=2", "--set", "view.size=32", "--set", "view.spp=2"]) == 0
    r = exr.read_layers(out / "frames" / "f0001" / "textures.exr", {"roughness": None})["roughness"][..., 0]
    assert r.shape == ramp.shape and np.abs(r - ramp).max() < 1e-3  # half precision
    assert json.loads((out / "manifest.json").read_text())["roughness"] == "checkpoint"
    # a checkpoint without the map: the training set its run folder's manifest names
    del ck["neutral_roughness"]
    (tmp_path / "old").mkdir()
    torch.save(ck, tmp_path / "old" / "last.pt")
    (tmp_path / "old" / "manifest.json").write_text(json.dumps({"data": str(app_set)}))
    a = Asset.load(tmp_path / "old" / "last.pt")
    assert a.roughness_source == f"training set {app_set}" and np.array_equal(a.roughness(0.9), set_rough)
    (tmp_path / "old" / "manifest.json").unlink()
    b = Asset.load(tmp_path / "old" / "last.pt")
    assert b.roughness_source == "none" and np.all(b.roughness(0.9) == np.float32(0.9))


def test_map_vertices_read_only_covered_texels(app_ckpt):
    """Asset.map_vertices (the ICT retargeting score's vertices): garbage in masked-out texels
    moves none of them, and does move vertices that are left out."""
    from diffcap.apps.predict import Asset

    a = Asset.load(app_ckpt)
    G = a.model.cfg.geometry_size
    hole = np.ones((G, G), np.float32)
    hole[G // 4:G // 2, G // 3:2 * G // 3] = 0.0
    a.ck["geometry_mask"] = torch.from_numpy(hole)
    ids = a.map_vertices()
    g = np.random.default_rng(0).normal(0.0, 0.01, (1, G, G, 3)).astype(np.float32)
    g2 = g.copy()
    g2[0][hole < 0.5] = 1.0  # a metre away
    v, v2 = a.vertices(g)[0], a.vertices(g2)[0]
    assert 0 < len(ids) < a.template.n_vertices
    assert np.abs(v[ids] - v2[ids]).max() < 2e-6  # weights below 1e-6 on masked-out texels
    moved = np.nonzero(np.abs(v2 - v).max(1) > 1e-3)[0]
    assert len(moved) > 0 and not np.isin(moved, ids).any()
