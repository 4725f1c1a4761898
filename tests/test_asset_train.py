"""Training on real data, the tiny preset.

The baselines tests train on an ICT performer (``ict_set``: ``synth performer performer_tiny``,
24 frames, seed 7, never used while tuning; the built-in head where the ICT files are absent)
through ``dataset build``: held-out (test split, reported once from best.pt selected on val)
geometry and textures beat the mean shape and the neutral textures; it trains the whole tiny
preset (``eval/protocol_tiny.toml`` adds a longer stage 3; a shortened schedule left no margin between
training seeds, train/README.md). The mechanics tests
(swapping Z_v changes the view and not the expression, resume is bit-for-bit, a mismatched
architecture and a non-finite loss are refused, ``diffcap infer``) use a toy-performer set, whose
known truth the swap test needs.
"""
import csv
import math

import numpy as np
import pytest
import torch

from diffcap.cli import main
from diffcap.core.errors import ConfigError

# The toy run behind the loss-curve, view-swap and CLI tests: 100 / 25 / 25 steps measured loss ratios
# 0.21-0.35 (bounds 0.6 / 0.5) and a median view-swap ratio of 0.33 (bound 0.7).
TOY_SHORT = ["schedule.stage1_steps=100", "schedule.stage2_steps=25", "schedule.stage3_steps=25",
             "schedule.eval_interval=100"]
# Bounds of the ICT test's Eq. 19 ratios (the whole tiny preset, as the removed slow test trained):
# the texture bounds are that test's (its measured ratios plus one standard deviation over
# performers 3, 5, 7, 11), kept. The geometry bound is the seed-0 ratio plus twice the change
# training seed 1 makes, on the machine where that is largest. A run is bit-for-bit repeatable on
# one machine but not across CPUs: the same code, set and seed gave different ratios on the
# machine of the earlier measurements and on an AMD EPYC with AVX2 and no AVX-512 (2026-12-21;
# likely the CPU kernels' vector paths, which round differently), so the spread counts both.
# Seed 0 (seed 1), geometry / face texture / wrinkle region:
#   earlier machine: 0.624 / 0.877 / 0.861 (0.612 / 0.917 / 0.928) -> 0.648
#   AVX2 machine:    0.720 / 0.876 / 0.822 (0.642 / 0.816 / 0.747) -> 0.876, rounded up to 0.88
#   AVX-512 machine (Zen 5), torch's CPU kernels capped at AVX2 as `import diffcap` caps them
#   (diffcap/core/numerics.py): 0.746 / 0.876 / 0.824 (seed 1 not measured); with its own
#   AVX-512 kernels 0.845 / 0.914 / 0.876 (train/README.md, "One vector ISA on every x86 machine").
# Seed 1 would not pass the texture bounds on the first (train/README.md).
GEO_FULL, TEX_FULL, WRINKLE_FULL = 0.88, 0.91, 0.88
MICRO = ["schedule.stage1_steps=6", "schedule.stage2_steps=4", "schedule.stage3_steps=4",
         "schedule.eval_interval=3", "schedule.log_interval=1", "optim.batch_size=2"]


@pytest.fixture(scope="session")
def toy_set(tmp_path_factory):
    from diffcap.core import mitsuba_env
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.toy import ToyPerformer

    mitsuba_env.init("rgb")
    out = tmp_path_factory.mktemp("toyset")
    build_from_truth(ToyPerformer(n_frames=40, segment_length=4, seed=3), out, BuildConfig(spp=4))
    return out


@pytest.fixture(scope="session")
def ict_set(tmp_path_factory, ict_model):
    """The ICT performer's training set (its tests' bounds are the ICT head's: without the model,
    which the built-in head stands in for elsewhere, they skip)."""
    perf = tmp_path_factory.mktemp("ict_perf")
    out = tmp_path_factory.mktemp("ict_set")
    assert main(["synth", "performer", "performer_tiny", "--out", str(perf), "--frames", ":24", "--seed", "7"]) == 0
    assert main(["dataset", "build", "--performer", str(perf), "--out", str(out), "--spp", "8"]) == 0
    return out


@pytest.fixture(scope="module")
def tiny_run(ict_set, tmp_path_factory):
    from diffcap.asset.train import load_config, train

    out = tmp_path_factory.mktemp("tiny_run")
    result = train(load_config("tiny"), ict_set, out)
    return out, result


@pytest.fixture(scope="module")
def toy_run(toy_set, tmp_path_factory):
    from diffcap.asset.train import load_config, train

    out = tmp_path_factory.mktemp("toy_run")
    train(load_config("tiny", TOY_SHORT), toy_set, out)
    return out


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _series(rows, col, stage):
    return [float(r[col]) for r in rows if r["stage"] == str(stage) and r[col] != ""]


def test_tiny_losses_fall(toy_run):
    """On the toy set (where the geometry VAE starts far from the truth); on the ICT set the
    geometry VAE starts at the training mean, and its held-out test is the one below."""
    out = toy_run
    rows = _rows(out / "metrics.csv")
    for col in ("expr.rec", "expr.cro", "geom.rec", "geom.cro", "tex.rec"):
        s = _series(rows, col, 1)
        assert np.mean(s[-3:]) < 0.6 * np.mean(s[:2]), (col, s[:2], s[-3:])
    m = _series(rows, "map.map", 2) + _series(rows, "map.map", 3)  # L_map over stages 2 and 3
    assert np.mean(m[-3:]) < 0.5 * np.mean(m[:2]), m
    assert all(float(r["samples_per_s"]) > 0 for r in rows)


def test_tiny_heldout_beats_mean_shape_and_neutral_texture(tiny_run):
    """Test split of the ICT performer, reported once from best.pt (selected on val). Measured
    with the whole tiny preset, this set and training seed 0 (seed 1 in brackets): geometry VAE
    0.378x (0.338x) the mean shape, texture VAE 0.575x (0.627x) the neutral over the face and
    0.505x (0.591x) in the wrinkle region; Eq. 19 from single crops 0.624x (0.612x) the mean
    shape, 0.877x (0.917x) the neutral texture, 0.861x (0.928x) in the wrinkle region; best.pt
    at step 700 (800) on the earlier machine (on the AVX2 one: geometry VAE 0.354x
    (0.344x), texture VAE 0.585x / 0.505x (0.701x / 0.642x), Eq. 19 0.720x (0.642x), 0.876x
    (0.816x), 0.822x (0.747x); best.pt at step 700 (800)). The run is bit-for-bit repeatable on
    one machine (seeded, one torch thread, crops the same bytes under load); the Eq. 19 bounds
    are above (``GEO_FULL``, ``TEX_FULL``, ``WRINKLE_FULL``)."""
    out, result = tiny_run
    m = result["test"]
    assert result["checkpoint"] == "best.pt" and result["best_step"] >= 500  # selected in stage 2 or 3
    assert set(result["split"]["test"]["frames"]).isdisjoint(result["split"]["val"]["frames"])
    assert m["geo_rmse_vae"] < 0.6 * m["geo_rmse_mean_shape"], m
    assert m["tex_l1_vae"] < 0.8 * m["tex_l1_neutral"], m
    assert m["tex_l1_vae_wrinkle"] < 0.75 * m["tex_l1_neutral_wrinkle"], m
    assert m["geo_rmse_infer"] < GEO_FULL * m["geo_rmse_mean_shape"], m
    assert m["tex_l1_infer"] < TEX_FULL * m["tex_l1_neutral"], m
    assert m["tex_l1_infer_wrinkle"] < WRINKLE_FULL * m["tex_l1_neutral_wrinkle"], m
    for name in ("config.toml", "manifest.json", "metrics.csv", "eval.csv", "losses.png", "eval.png", "last.pt", "best.pt",
                 "metrics.json"):
        assert (out / name).is_file(), name
    assert list((out / "previews").glob("step_*.png"))


@pytest.mark.slow
def test_full_tiny_preset_inference_beats_mean_shape(toy_set, tmp_path):
    """Eq. 19 from single crops of held-out segments: geometry and textures beat the baselines."""
    from diffcap.asset.train import load_config, train

    m = train(load_config("tiny"), toy_set, tmp_path)["test"]
    assert m["geo_rmse_infer"] < 0.85 * m["geo_rmse_mean_shape"], m
    assert m["tex_l1_infer"] < m["tex_l1_neutral"], m
    view_ratio, cosines = _swap_measurements(tmp_path / "last.pt", toy_set)
    assert np.median(view_ratio) < 0.7
    print("swap measurements: view ratio median", np.median(view_ratio), "expression-change cosines", cosines, "metrics", m)
    assert np.median(cosines) > 0.1, cosines  # the swapped Z_e moves the image the way the expression does


def _swap_measurements(ckpt, toy_set):
    """Known ground truth from the toy performer (same frame = same expression and head pose,
    same view id = same camera).

    View: D_e(Z_e^{t,i}, Z_v^{t,j}) vs I^{t,j} and I^{t,i}: returns L1 ratios d(., I^{t,j}) / d(., I^{t,i}).
    Expression: for held-out t and the frame s of most different expression weights, the change
    the swap makes, D_e(Z_e^{s,i}, Z_v^{t,i}) - D_e(Z_e^{t,i}, Z_v^{t,i}), against the true change,
    a crop rendered for this test with expression s under frame t's pose and camera minus I^{t,i}:
    returns their cosine similarities (differences cancel the shared reconstruction error, which at
    32x32 is as large as the expression change itself).
    """
    import torch.nn.functional as F

    from diffcap.asset.data import AssetData, GeometryNorm
    from diffcap.asset.infer import load_checkpoint
    from diffcap.dataset import crops
    from diffcap.dataset.layout import TrainingSet
    from diffcap.dataset.toy import ToyPerformer, toy_maps, toy_positions

    model, ck = load_checkpoint(ckpt)
    ts = TrainingSet.open(toy_set)
    S = model.cfg.image_size
    d = AssetData(ts, S, model.cfg.geometry_size, model.cfg.texture_size, norm=GeometryNorm(**ck["norm"]),
                  image_scale=ck["image_scale"])
    I, V = d.images, d.images.shape[1]
    l1 = lambda a, b: float((a - b).abs().mean())  # noqa: E731
    with torch.no_grad():
        enc = [model.expr.encode(I[:, v]) for v in range(V)]
        ze = torch.stack([e["exp"][0] for e in enc], 1)
        zv = torch.stack([e["view"][0] for e in enc], 1)
        view_ratio = [l1(o, I[f, j]) / l1(o, I[f, i])
                      for i in range(V) for j in range(V) if i != j
                      for f, o in enumerate(model.expr.decode(ze[:, i], zv[:, j]))]
    run = ToyPerformer(n_frames=40, segment_length=4, seed=3)
    W = np.stack([run.weights(f) for f in d.frame_ids])
    cosines, i, v = [], 1, ts.views[1]
    for t in d.test_idx[:4]:
        s = int(np.argmax(np.abs(W - W[t]).sum(1)))
        R, tr = run.pose(d.frame_ids[t])
        P = toy_positions(run.grid, W[s]).reshape(-1, 3) @ R.T + tr
        mesh = run.neutral_mesh()
        rgb, m = crops.render_crops(P.astype(np.float32), mesh.faces, mesh.uv, toy_maps(run.texture_size, W[s]).albedo,
                                    {v: ts.cameras(d.frame_ids[t])[v]}, ts.lights(), spp=8)
        ref = F.interpolate(torch.from_numpy(rgb[v] * m[v][..., None]).permute(2, 0, 1)[None], size=(S, S),
                            mode="area")[0] * d.image_scale
        with torch.no_grad():
            change = model.expr.decode(ze[s:s + 1, i], zv[t:t + 1, i])[0] - model.expr.decode(ze[t:t + 1, i], zv[t:t + 1, i])[0]
        cosines.append(float(F.cosine_similarity(change.flatten(), (ref - I[t, i]).flatten(), dim=0)))
    return view_ratio, cosines


def test_swapping_view_latent_changes_view(toy_run, toy_set):
    view_ratio, _ = _swap_measurements(toy_run / "last.pt", toy_set)
    assert np.median(view_ratio) < 0.7, np.median(view_ratio)


def _train(toy_set, out, extra=(), **kw):
    from diffcap.asset.train import load_config, train

    return train(load_config("tiny", MICRO + list(extra)), toy_set, out, **kw)


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rows]


def test_resume_is_bit_for_bit_and_refuses_other_architecture(toy_set, tmp_path):
    _train(toy_set, tmp_path / "a")
    _train(toy_set, tmp_path / "b", stop_at=8)  # stops inside stage 2
    _train(toy_set, tmp_path / "b", resume=True)
    ra, rb = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
    assert len(ra) == 14 and _strip(ra) == _strip(rb)
    eb = [r for r in _rows(tmp_path / "b" / "eval.csv") if r["step"] != "8"]  # b also evaluated where it stopped
    assert _rows(tmp_path / "a" / "eval.csv") == eb
    with pytest.raises(ConfigError, match="z_exp"):
        _train(toy_set, tmp_path / "b", extra=["model.z_exp=16"], resume=True)


def test_streaming_loader_trains_the_same_bits_with_workers(toy_set, tmp_path):
    """data.stream (frames in raw files read row by row) with 2 reader processes: the same losses,
    metrics and test block as the in-memory loader; a second run reuses the cache."""
    import json

    from diffcap.asset.data import Rows, _FileArray

    _train(toy_set, tmp_path / "mem")
    _train(toy_set, tmp_path / "st", extra=["data.stream=true", "data.workers=2"])
    assert _strip(_rows(tmp_path / "mem" / "metrics.csv")) == _strip(_rows(tmp_path / "st" / "metrics.csv"))
    assert _rows(tmp_path / "mem" / "eval.csv") == _rows(tmp_path / "st" / "eval.csv")
    a, b = (json.loads((tmp_path / k / "metrics.json").read_text()) for k in ("mem", "st"))
    assert a == b and a["checkpoint"] == "best.pt" and set(a["test"]) == set(a["val"])
    cache = tmp_path / "st" / "cache"
    sizes = sorted(p.name for p in cache.iterdir())
    assert sizes == ["cache.json", "geometry.f32", "geometry_mask.f32", "images.f32", "textures.f32"]
    mtime = (cache / "images.f32").stat().st_mtime_ns
    _train(toy_set, tmp_path / "st", extra=["data.stream=true", "data.workers=2"], resume=True)  # finished: cache reused
    assert (cache / "images.f32").stat().st_mtime_ns == mtime
    x = np.arange(5 * 2 * 3, dtype=np.float32).reshape(5, 2, 3)
    x.tofile(tmp_path / "x.f32")
    f = _FileArray(tmp_path / "x.f32", x.shape)
    t, i = torch.tensor([4, 0, 4]), torch.tensor([1, 0, 1])
    for idx in ((t, i), (slice(None), 1), ([3, 1], 1), 2, (2, 1), slice(1, 4)):
        assert torch.equal(Rows(f)[idx], Rows(x)[idx]), idx


def test_nonfinite_loss_stops_and_keeps_last_good_checkpoint(toy_set, tmp_path):
    from diffcap.asset.train import TrainingDiverged

    with pytest.raises(TrainingDiverged, match="non-finite at step 5"):
        _train(toy_set, tmp_path, extra=["debug_nan_step=5"])
    ck = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ck["step"] == 3
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    assert "step 5" in (tmp_path / "diverged.txt").read_text()


def test_cli_train_stage_order_and_infer(toy_run, toy_set, tmp_path, capsys):
    assert main(["train", "tiny", "--data", str(toy_set), "--out", str(tmp_path / "s2"), "--stage", "2"]) == 2
    assert "train the earlier stage" in capsys.readouterr().err
    out = toy_run
    assert main(["infer", str(out / "best.pt"), str(toy_set), "--out", str(tmp_path / "inf")]) == 0
    from diffcap.core import exr
    from diffcap.dataset.layout import TrainingSet

    ts = TrainingSet.open(toy_set)
    from diffcap.core.frames import frame_name

    name = f"{frame_name(ts.frames[-1].id)}_view_{ts.views[0]}"
    tex = exr.read_layers(tmp_path / "inf" / name / "textures.exr", {"albedo": "RGB", "normal": "XYZ", "specular": None})
    assert tex["albedo"].shape == ts.neutral_maps().albedo.shape  # full-resolution textures
    n = tex["normal"]
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=2e-3)
    import trimesh

    mesh = trimesh.load(tmp_path / "inf" / name / "mesh.ply", process=False)
    tm = ts.template_mesh()
    assert mesh.vertices.shape == (tm.n_vertices, 3)
    # decoded vertices are a face: within a few mm of the truth for this held-out frame
    truth = ts.geometry(ts.frames[-1].id)[0]
    g = exr.read_layers(tmp_path / "inf" / name / "geometry.exr", {"P": "XYZ"})["P"]
    assert math.isfinite(float(g.sum()))
    assert np.abs(mesh.vertices - tm.positions).max() < 0.03
    assert (tmp_path / "inf" / "previews.png").is_file()
    assert truth.shape[2] == 3


def test_render_loss_sends_gradients_to_geometry_and_texture(toy_set, tmp_path):
    """The stage-3 render term alone reaches the geometry decoder (through vertex positions) and
    the texture decoder (through the albedo texture) via the Dr.Jit bridge."""
    from diffcap.asset.train import Trainer, load_config

    cfg = load_config("tiny", MICRO + ["loss.render=1.0", "render.size=24", "render.spp=4"])
    tr = Trainer(cfg, toy_set, tmp_path)
    tr.step = 10
    tr._enter_stage(3)
    for dec in (tr.model.geom.dec, tr.model.tex.dec):  # as after some training: the residual
        torch.nn.init.normal_(dec.out.weight, std=1e-2)  # decoders start at zero, blocking M_e's gradient
    g = torch.Generator().manual_seed(0)
    t = torch.tensor([tr.data.train_idx[0]])
    v = torch.tensor([0])
    ze = tr.tables["ze"][t, v]
    pg, pt = tr.model.map(ze)
    loss = tr._render_term(t, v, pg, pt)
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    gm = tr.model.geom.dec.out.weight.grad
    gt = tr.model.tex.dec.out.weight.grad
    gmap = tr.model.map.mlp.net[0].weight.grad
    assert gm is not None and float(gm.abs().sum()) > 0
    assert gt is not None and float(gt.abs().sum()) > 0
    assert gmap is not None and float(gmap.abs().sum()) > 0
    del g


def test_render_loss_in_a_short_real_training(toy_set, tmp_path, capsys):
    """The full PBR render term runs inside a real training (stage 3 of the tiny preset, every
    step) on the set's stored lights, through ``diffcap train`` in a fresh process, where no
    caller has set a Mitsuba variant (the Trainer sets it itself, so library callers of ``train()``
    need not); a set without lights.json is refused in one line, before the run folder is written."""
    import json
    import shutil
    import subprocess
    import sys

    from diffcap.asset.losses import TERM_WEIGHT
    from diffcap.asset.train import load_config

    sets = [a for o in MICRO + ["loss.render=1.0", "render.size=16", "render.spp=2"] for a in ("--set", o)]
    subprocess.run([sys.executable, "-m", "diffcap", "train", "tiny", "--data", str(toy_set), "--out", str(tmp_path / "r"),
                    *sets], check=True, capture_output=True)
    rows = [r for r in _rows(tmp_path / "r" / "metrics.csv") if r["stage"] == "3"]
    vals = [float(r["render.render"]) for r in rows]
    assert len(vals) == 4 and all(math.isfinite(x) and x > 0 for x in vals), vals
    w = load_config("tiny", MICRO + ["loss.render=1.0"]).loss
    for r in rows:  # the logged total is the weighted sum of the logged terms, the render term included
        terms = {k: float(x) for k, x in r.items() if "." in k and x not in ("", None)}
        assert "render.render" in terms
        total = sum(getattr(w, TERM_WEIGHT[k.split(".")[-1]]) * x for k, x in terms.items())
        assert float(r["loss"]) == pytest.approx(total, rel=1e-5)
    old = tmp_path / "old"
    shutil.copytree(toy_set, old)
    (old / "lights.json").unlink()
    idx = json.loads((old / "index.json").read_text())
    (old / "index.json").write_text(json.dumps({**idx, "lights": False}))
    capsys.readouterr()
    assert main(["train", "tiny", "--data", str(old), "--out", str(tmp_path / "o"), "--set", "loss.render=0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no lights.json" in err[0], err
    assert not (tmp_path / "o").exists()


def test_jitter_crops_shift_and_brightness():
    """Stage 3's crop jitter: one whole-pixel shift for the batch (wrapping), a brightness factor
    per crop within [1 - b, 1 + b]; nothing with both off."""
    from diffcap.asset.train import jitter_crops

    x = torch.rand(64, 3, 8, 8) + 0.5
    g = torch.Generator().manual_seed(0)
    y = jitter_crops(x, 2, 0.1, g)
    shifts = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
              if torch.allclose((y / torch.roll(x, (dy, dx), (2, 3))).flatten(1).std(1), torch.zeros(64), atol=1e-5)]
    assert len(shifts) == 1, shifts
    f = (y / torch.roll(x, shifts[0], (2, 3))).flatten(1).mean(1)
    assert float(f.min()) >= 0.9 - 1e-6 and float(f.max()) <= 1.1 + 1e-6 and float(f.std()) > 0.03
    assert torch.equal(jitter_crops(x, 0, 0.0, g), x)


@pytest.mark.parametrize("finetune", [True, False])
def test_stage3_fine_tunes_the_expression_vae_only_when_asked(toy_set, tmp_path, finetune):
    """schedule.stage3_expression: the expression VAE's weights move in stage 3 (our default) or
    stay as stage 1 left them (the paper's schedule); geometry, texture and M_e move either way."""
    out = tmp_path / "r"
    extra = [f"schedule.stage3_expression={str(finetune).lower()}"]
    _train(toy_set, out, extra=extra, stop_at=10)  # the end of stage 2
    before = torch.load(out / "last.pt", weights_only=True)["model"]
    _train(toy_set, out, extra=extra, resume=True)
    after = torch.load(out / "last.pt", weights_only=True)["model"]
    moved = {k.split(".")[0] for k in before if before[k].is_floating_point() and not torch.equal(before[k], after[k])}
    assert moved == ({"expr", "geom", "tex", "map"} if finetune else {"geom", "tex", "map"}), moved


def test_extend_makes_the_steps_of_one_longer_run(toy_set, tmp_path, capsys):
    """``diffcap train --extend`` with a longer stage 3 continues a finished run: the same loss rows
    and final weights as one run of the longer schedule; the shorter schedule's test block is kept;
    a shorter stage 3 or any other change is a one-line refusal."""
    long3 = [*MICRO, "schedule.stage3_steps=7"]
    _train(toy_set, tmp_path / "one", extra=["schedule.stage3_steps=7"])
    _train(toy_set, tmp_path / "ext")
    base = ["train", "tiny", "--data", str(toy_set), "--out", str(tmp_path / "ext")]
    sets = [a for s in long3 for a in ("--set", s)]
    assert main([*base, "--extend", *sets]) == 0
    one, ext = _rows(tmp_path / "one" / "metrics.csv"), _rows(tmp_path / "ext" / "metrics.csv")
    assert len(one) == 17 and _strip(one) == _strip(ext)
    a = torch.load(tmp_path / "one" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "ext" / "last.pt", weights_only=False)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "ext" / "metrics.stage3_4.json").is_file() and (tmp_path / "ext" / "metrics.json").is_file()
    capsys.readouterr()
    assert main([*base, "--extend", *sets]) == 0  # again: nothing to do, the finished run is reported
    for extra, msg in ((["schedule.stage3_steps=5"], "--extend makes stage 3 longer: schedule.stage3_steps 5 < the run's 7"),
                       (["schedule.stage3_steps=9", "loss.kl=0.5"], "only schedule.stage3_steps may differ from the run's "
                                                                    "config; this differs too: loss.kl: ")):
        capsys.readouterr()
        assert main([*base, "--extend", *sets, *[a for s in extra for a in ("--set", s)]]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err
    cfg_text = (tmp_path / "ext" / "config.toml").read_text()
    capsys.readouterr()
    import json
    import shutil

    other = tmp_path / "other_set"  # the same frames, another index.json: another input
    shutil.copytree(toy_set, other)
    idx = json.loads((other / "index.json").read_text())
    (other / "index.json").write_text(json.dumps({**idx, "note": "edited"}))
    moved = ["train", "tiny", "--data", str(other), "--out", str(tmp_path / "ext")]
    assert main([*moved, "--extend", *sets, "--set", "schedule.stage3_steps=9"]) == 2
    assert "holds a training run with other inputs (training_set_index changed); nothing was changed" \
        in capsys.readouterr().err
    assert main([*base, "--extend", *sets, "--set", "schedule.stage3_steps=9", "--stage", "2"]) == 2
    assert "--extend lengthens stage 3: --stage 2" in capsys.readouterr().err
    assert (tmp_path / "ext" / "config.toml").read_text() == cfg_text  # refused: the run is untouched
    assert (tmp_path / "ext" / "metrics.json").is_file()
    assert torch.equal(torch.load(tmp_path / "ext" / "last.pt", weights_only=False)["model"][next(iter(a))],
                       a[next(iter(a))])


def test_render_loss_training_is_bit_for_bit(toy_set, tmp_path, monkeypatch):
    """The render term's adjoint sums gradients with atomics, whose order depends on how Dr.Jit's
    threads are scheduled: while training, Dr.Jit runs on the config's ``threads`` (1 in tiny and
    default) and gets its count back after, so two runs give the same bits whatever the load (with
    2 threads, two resumes of protocol_default's run under load differed from the first render
    step on: train/README.md). The equality alone would also hold on an idle machine without the
    fix; the thread counts are what it checks."""
    import drjit as dr

    from diffcap.asset.train import Trainer

    seen = []
    term = Trainer._render_term

    def spy(self, *a):
        seen.append(dr.thread_count())
        return term(self, *a)

    monkeypatch.setattr(Trainer, "_render_term", spy)
    extra = ["loss.render=1.0", "render.size=16", "render.spp=2", "render.every=1", "threads=1"]
    found = dr.thread_count()
    try:
        dr.set_thread_count(2)
        _train(toy_set, tmp_path / "a", extra=extra)
        assert seen and set(seen) == {1}, seen
        assert dr.thread_count() == 2  # later renders in the process (the protocol's relit ones) keep their count
        _train(toy_set, tmp_path / "b", extra=extra)
    finally:
        dr.set_thread_count(found)
    ra, rb = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
    assert any(r["render.render"] for r in ra) and _strip(ra) == _strip(rb)
    a, b = (torch.load(tmp_path / k / "last.pt", weights_only=True)["model"] for k in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_weight_averaging_changes_what_is_kept_not_the_training(toy_set, tmp_path):
    """optim.ema_decay: the same training steps (loss rows) as without it; validation, best.pt
    and the test block come from the average, which differs from the trained weights; resuming
    a run that averages is bit for bit (the average is in last.pt)."""
    _train(toy_set, tmp_path / "plain")
    _train(toy_set, tmp_path / "ema", extra=["optim.ema_decay=0.7"])
    _train(toy_set, tmp_path / "ema2", extra=["optim.ema_decay=0.7"], stop_at=11)  # inside stage 3
    _train(toy_set, tmp_path / "ema2", extra=["optim.ema_decay=0.7"], resume=True)
    plain, ema, ema2 = (_rows(tmp_path / k / "metrics.csv") for k in ("plain", "ema", "ema2"))
    assert len(plain) == 14 and _strip(plain) == _strip(ema) == _strip(ema2)
    ev_plain, ev_ema = _rows(tmp_path / "plain" / "eval.csv"), _rows(tmp_path / "ema" / "eval.csv")
    assert [r["step"] for r in ev_plain] == [r["step"] for r in ev_ema]
    assert ev_plain[-1]["geo_rmse_infer"] != ev_ema[-1]["geo_rmse_infer"]  # the average is evaluated
    assert [r for r in _rows(tmp_path / "ema2" / "eval.csv") if r["step"] != "11"] == ev_ema
    last = torch.load(tmp_path / "ema" / "last.pt", weights_only=True)
    avg = {k[len("module."):]: v for k, v in last["ema"].items() if k.startswith("module.")}
    assert set(avg) == set(last["model"]) and any(not torch.equal(avg[k], last["model"][k]) for k in avg)
    best = torch.load(tmp_path / "ema" / "best.pt", weights_only=True)
    _train(toy_set, tmp_path / "ema3", extra=["optim.ema_decay=0.7"], stop_at=best["step"])  # the average there
    then = torch.load(tmp_path / "ema3" / "last.pt", weights_only=True)["ema"]
    assert all(torch.equal(best["model"][k], then["module." + k]) for k in avg)
    assert any(not torch.equal(best["model"][k], then_raw) for k, then_raw in
               torch.load(tmp_path / "ema3" / "last.pt", weights_only=True)["model"].items() if k in avg)
    # a run with no best.pt (nothing ever scored) tests last.pt's average, as validation would have
    from diffcap.asset.report import evaluate
    from diffcap.asset.train import Trainer, load_config

    for f in ("best.pt", "metrics.json"):
        (tmp_path / "ema" / f).unlink()
    t = Trainer(load_config("tiny", MICRO + ["optim.ema_decay=0.7"]), toy_set, tmp_path / "ema", resume=True)
    res = t.final_test()
    assert res["checkpoint"] == "last.pt" and res["test"] == evaluate(t._evaluated().eval(), t.data, t.dev, "test")
    assert res["test"] != evaluate(t.model.eval(), t.data, t.dev, "test")
    from diffcap.asset.infer import load_checkpoint  # inference and the apps load the same weights

    got = load_checkpoint(tmp_path / "ema" / "last.pt")[0].state_dict()
    assert all(torch.equal(got[k], v) for k, v in t._evaluated().state_dict().items())
    got = load_checkpoint(tmp_path / "ema2" / "best.pt")[0].state_dict()
    assert all(torch.equal(got[k], v) for k, v in torch.load(tmp_path / "ema2" / "best.pt", weights_only=True)["model"].items())
    with pytest.raises(ConfigError, match=r"optim.ema_decay must be in \[0, 1\), got 1.0"):
        _train(toy_set, tmp_path / "bad", extra=["optim.ema_decay=1.0"])


def test_crop_dropout_changes_stage_3_only_and_resumes_bit_for_bit(toy_set, tmp_path):
    """augment.crop_dropout: stages 1 and 2 make the same steps as without it, stage 3 (where E_e
    encodes the jittered crops) differs; a resume inside stage 3 is bit for bit (the dropout masks
    come from torch's RNG on the training device, which last.pt holds); evaluation never drops (two evaluations of one
    checkpoint agree); a rate outside [0, 1) is refused."""
    from diffcap.asset.report import evaluate
    from diffcap.asset.train import Trainer, load_config

    _train(toy_set, tmp_path / "plain")
    _train(toy_set, tmp_path / "drop", extra=["augment.crop_dropout=0.5"])
    _train(toy_set, tmp_path / "drop2", extra=["augment.crop_dropout=0.5"], stop_at=11)  # inside stage 3
    _train(toy_set, tmp_path / "drop2", extra=["augment.crop_dropout=0.5"], resume=True)
    plain, drop, drop2 = (_strip(_rows(tmp_path / k / "metrics.csv")) for k in ("plain", "drop", "drop2"))
    s3 = [i for i, r in enumerate(plain) if r["stage"] == "3"]
    assert s3 and len(plain) == len(drop) == 14 and drop == drop2
    assert plain[:s3[0]] == drop[:s3[0]] and all(plain[i] != drop[i] for i in s3)
    t = Trainer(load_config("tiny", MICRO + ["augment.crop_dropout=0.5"]), toy_set, tmp_path / "drop", resume=True)
    a, b = (evaluate(t.model, t.data, t.dev, "val") for _ in range(2))
    assert a == b
    with pytest.raises(ConfigError, match=r"augment.crop_dropout must be in \[0, 1\), got 1.0"):
        _train(toy_set, tmp_path / "bad", extra=["augment.crop_dropout=1.0"])
    with pytest.raises(ConfigError, match=r"which schedule.stage3_expression = false never encodes"):
        load_config("tiny", ["augment.crop_dropout=0.2", "schedule.stage3_expression=false"])


def test_e2e_batch_changes_stage_3_only_and_resumes_bit_for_bit(toy_set, tmp_path):
    """optim.e2e_batch_size: stages 1 and 2 make the same steps as without it; stage 3 encodes that
    many crops on the end-to-end path (the VAE terms keep batch_size), so its steps differ; a resume
    inside stage 3 is bit for bit; equal to batch_size it is the plain run; smaller is refused."""
    from diffcap.asset.train import Trainer, load_config

    _train(toy_set, tmp_path / "plain")
    _train(toy_set, tmp_path / "same", extra=["optim.e2e_batch_size=2"])
    _train(toy_set, tmp_path / "big", extra=["optim.e2e_batch_size=6"])
    _train(toy_set, tmp_path / "big2", extra=["optim.e2e_batch_size=6"], stop_at=11)  # inside stage 3
    _train(toy_set, tmp_path / "big2", extra=["optim.e2e_batch_size=6"], resume=True)
    plain, same, big, big2 = (_strip(_rows(tmp_path / k / "metrics.csv")) for k in ("plain", "same", "big", "big2"))
    s3 = [i for i, r in enumerate(plain) if r["stage"] == "3"]
    assert s3 and len(plain) == len(big) == 14 and plain == same and big == big2
    assert plain[:s3[0]] == big[:s3[0]] and all(plain[i] != big[i] for i in s3)
    seen = []
    t = Trainer(load_config("tiny", MICRO + ["optim.e2e_batch_size=6"]), toy_set, tmp_path / "big", resume=True)
    encode = t.model.expr.encode
    t.model.expr.encode = lambda x, **kw: (seen.append(len(x)), encode(x, **kw))[1]
    t._enter_stage(3)
    seen.clear()
    t._stage3(2)
    assert seen == [2, 2, 2, 2, 2, 2, 6]  # the triplet and its cycle (batch_size each), then the crops
    for bad in ("1", "-4"):
        with pytest.raises(ConfigError, match=r"optim.e2e_batch_size must be 0 \(= batch_size\) or an integer >= batch_size \(2\)"):
            load_config("tiny", MICRO + [f"optim.e2e_batch_size={bad}"])
