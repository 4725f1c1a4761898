"""``diffcap eval``: a protocol end to end on a micro-sized variant of ``protocol_tiny``.

The micro variant keeps the tiny protocol's ICT performer (synth/performer_tiny, 12 frames) and every
training (ours and the three ablated assets, the two baselines) with a few steps each and relights three
methods (this file's default tests: 1.5 min of CPU time, measured on the shared 2-core box under load).
The default suite checks every table and figure, then a second run from scratch on the same performer and
training set must give the same numbers (deterministic for a seed); the ``slow`` tests rerun into the
same folder (resume: nothing retrained) and run the full tiny protocol.
"""
import json
import os
import tomllib

import pytest
import torch

from diffcap.asset.infer import load_checkpoint
from diffcap.asset.nets import NetConfig
from diffcap.asset.texture import TextureVAE, compose_full, upsample_stack
from diffcap.cli import main

MICRO_RELIT = ("ours", "no_wrinkle_maps", "mean_shape")
"""Relit in the default suite (every method is relit in the slow full tiny protocol)."""
HAVE_ICT = os.environ.get("DIFFCAP_ICT_PATH") != "builtin"  # conftest: no ICT files -> the built-in head
MICRO = ["data.frames=12", "data.segment_length=3", "asset.overrides=['schedule.stage1_steps=6','schedule.stage2_steps=4',"
         "'schedule.stage3_steps=4','schedule.eval_interval=100','optim.batch_size=2']",
         "laine.steps=6", "laine.eval_interval=3", "lombardi.vae_steps=4", "lombardi.encoder_steps=6",
         "lombardi.eval_interval=3", "relight.frames=1", "relight.size=20", "relight.spp=4",
         "relight.envmap_height=8", "ablation.novel_views=[[50.0, 0.0]]", "ablation.crop_texels=32",
         f"relight.methods={list(MICRO_RELIT)}"]

FIGURES = ["fig19_geometry_rmse_per_frame.png", "table2_geometry_rmse.png", "geometry_first_test_frame.png",
           "ablation_view_disentanglement.png", "ablation_pose_jitter.png", "ablation_wrinkle_maps_crops_albedo.png",
           "ablation_wrinkle_maps_crops_normal.png", "ablation_textures_per_frame.png", "relit_grid_ours.png"]
ASSETS = ("ours", "no_wrinkle_maps", "no_disentangle", "no_pose_aug")
RELIT = ("ours", "ours_static_tex", "no_wrinkle_maps", "no_disentangle", "no_pose_aug", "laine", "lombardi",
         "mean_shape")


def _numbers(res):
    """Every number of results.json except the runtime and the run-folder paths."""
    return {k: v for k, v in res.items() if k not in ("runtime_s", "sources", "protocol")}


def _run(out, extra=()):
    args = ["eval", "tiny", "--out", str(out)]
    for s in [*MICRO, *extra]:
        args += ["--set", s]
    assert main(args) == 0
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_micro")
    return out, _run(out)


def _check_tables_and_figures(out, res, relit):
    """Every table of results.json and report.md and every figure, for the methods ``relit`` relit."""
    ratio = res["table2"]["mean_shape"]["geo_rmse_mm"] / res["table2"]["mean_shape"]["geo_rmse"]
    for m in (*ASSETS, "laine", "lombardi", "mean_shape"):
        assert res["table2"][m]["geo_rmse"] > 0
        # one normalisation for every method: mm = normalised x (scale in m) x 1000
        assert res["table2"][m]["geo_rmse_mm"] == pytest.approx(res["table2"][m]["geo_rmse"] * ratio, rel=1e-9)
        assert res["maps"][m]["geo_rmse"] == pytest.approx(res["table2"][m]["geo_rmse"], rel=1e-9)
    assert res["table2"]["laine"]["paper"] == 0.015061 and res["table2"]["ours"]["paper"] == 0.010205
    assert res["table2"]["lombardi"]["paper"] == 0.012564
    assert res["performer"]["kind"] == ("ict" if HAVE_ICT else "builtin")
    assert res["fig19"]["frame_ids"] == res["split"]["test_frames"]
    rl = res["relit"]
    assert rl["lights"] == ["dome_full", rl["lights"][1], "env_sky", "env_studio", "env_sunset", "point", "area"]
    assert set(rl["overall"]) == {"truth_reseeded", *relit}
    for m in relit:
        for L in rl["lights"]:
            v = rl["by_light"][m][L]
            assert 0 < v["psnr"] <= 100 and -1 <= v["ssim"] <= 1 and 0 <= v["flip_ldr"] <= 1 and v["flip_hdr"] >= 0
        assert set(rl["by_view"][m]) == {"capture_v00", "novel"}
    ab = res["ablations"]
    assert set(ab["disentanglement"]["geo_rmse_by_view"]) == {"ours", "no_disentangle"}
    assert set(ab["pose_augmentation"]) == {"ours", "no_pose_aug"}
    assert set(ab["wrinkle_maps"]) == {"ours", "no_wrinkle_maps", "crop"}
    assert set(ab["static_textures"]) == {"ours", "ours_static_tex", "dynamic_fraction"}
    assert ab["wrinkle_maps"]["ours"] == ab["static_textures"]["ours"]
    for m in ("ours", "no_wrinkle_maps", "ours_static_tex"):  # dynamic texels are where the errors are
        v = ab["static_textures" if m == "ours_static_tex" else "wrinkle_maps"][m]
        assert v["albedo_rel_dynamic"] > v["albedo_rel_full"] > 0 and v["normal_deg_dynamic"] > v["normal_deg_full"]
    for f in FIGURES + [f"relit_{L}_{v}.png" for L in rl["lights"] for v in ("capture_v00", "novel")]:
        assert (out / "figures" / f).stat().st_size > 1000, f
    rep = (out / "report.md").read_text()
    for s in ("small-data numbers", "Table 2", "0.015061", "0.012564", "0.010205", "LPIPS skipped", "Per lighting",
              "Per view", "Without expression/view disentanglement", "rigid jitter", "Without wrinkle maps",
              "Fig. 15", "relit PSNR", "ICT Face Model performer" if HAVE_ICT else "builtin face model performer"):
        assert s in rep, s
    for f in FIGURES + [f"relit_{L}_{v}.png" for L in rl["lights"] for v in ("capture_v00", "novel")]:
        assert f"figures/{f}" in rep, f
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and "results.json" in man["outputs"]
    for sub in ("performer", *[f"train/{a}" for a in ASSETS], "baselines/laine", "baselines/lombardi"):
        assert json.loads((out / sub / "manifest.json").read_text())["status"] == "complete"
        assert res["sources"][sub.split("/")[-1]] == str(out / sub)


def test_micro_protocol_writes_every_table_and_figure(micro):
    out, res = micro
    _check_tables_and_figures(out, res, MICRO_RELIT)
    assert res["performer"]["frames"] == 12
    assert res["split"]["test_frames"] == [6, 7, 8]  # 4 segments of 3 frames: 1 test, 1 val, 2 train
    ab = res["ablations"]
    assert set(ab["disentanglement"]["geo_rmse_by_view"]["ours"]) == {"train:v00", "train:v01", "train:v02",
                                                                        "novel:az+50_el+0"}
    assert ab["pose_augmentation"]["ours"]["frame_pairs"] == 2
    assert ab["wrinkle_maps"]["crop"]["map_size"] == [256, 256] and ab["wrinkle_maps"]["crop"]["size"] == 32


def test_the_wrinkle_map_ablation_is_its_own_training(micro):
    """train/no_wrinkle_maps is a separate run of the direct-prediction architecture: its texture VAE's
    base is flat (no neutral detail to add back) and it was trained, not copied from ours."""
    out, _ = micro
    ours, _ = load_checkpoint(out / "train/ours/last.pt")
    abl, _ = load_checkpoint(out / "train/no_wrinkle_maps/last.pt")
    assert ours.cfg.wrinkle_maps and not abl.cfg.wrinkle_maps
    base = abl.tex.neutral
    assert torch.equal(base, base[:, :1, :1].expand_as(base))
    assert not torch.equal(ours.tex.neutral, ours.tex.neutral[:, :1, :1].expand_as(ours.tex.neutral))
    assert not torch.equal(abl.tex.dec.state_dict()[next(iter(abl.tex.dec.state_dict()))],
                           ours.tex.dec.state_dict()[next(iter(ours.tex.dec.state_dict()))])
    cfgs = {n: tomllib.loads((out / f"train/{n}/config.toml").read_text()) for n in ("ours", "no_wrinkle_maps")}
    assert cfgs["ours"]["model"]["wrinkle_maps"] is True
    assert cfgs["no_wrinkle_maps"]["model"]["wrinkle_maps"] is False


def test_full_textures_without_wrinkle_maps_carry_no_neutral_detail():
    """TextureVAE.full: with wrinkle maps W upsampled + the full-resolution neutral; without, the
    decoded stack (W + flat base) upsampled, whatever the full-resolution neutral holds."""
    g = torch.Generator().manual_seed(0)
    neutral = torch.rand(7, 8, 8, generator=g)
    w = 0.1 * torch.rand(1, 7, 8, 8, generator=g)
    nf_a, nf_b = torch.rand(7, 32, 32, generator=g), torch.rand(7, 32, 32, generator=g)
    net = NetConfig([8], [8])
    direct = TextureVAE(8, 4, net, neutral, wrinkle_maps=False)
    flat = neutral.mean(dim=(1, 2), keepdim=True)
    assert torch.allclose(direct.neutral, flat.expand_as(neutral))
    assert torch.equal(direct.full(w, nf_a), direct.full(w, nf_b))
    assert torch.allclose(direct.full(w, nf_a), upsample_stack(w + flat, (32, 32)))
    wr = TextureVAE(8, 4, net, neutral)
    assert torch.allclose(wr.full(w, nf_a), compose_full(w, nf_a))
    assert not torch.allclose(wr.full(w, nf_a), wr.full(w, nf_b))


def test_protocol_is_deterministic_for_a_seed(micro, tmp_path):
    """A second run from scratch (same training set, no ablation trainings, to keep it short)
    gives the same numbers for every method it shares with the first."""
    out, res = micro
    keep = ["ours", "mean_shape"]
    res2 = _run(tmp_path / "again", [f"data.performer={out / 'performer'}", f"data.training_set={out / 'dataset'}",
                                     "ablation.wrinkle=false", "ablation.disentangle=false", "ablation.pose=false",
                                     f"relight.methods={keep}"])
    assert {m: res2["table2"][m] for m in keep + ["laine", "lombardi"]} == {
        m: res["table2"][m] for m in keep + ["laine", "lombardi"]}
    for part in ("by_light", "by_view", "overall"):
        for m in keep + ["truth_reseeded"]:
            assert res2["relit"][part][m] == res["relit"][part][m], (part, m)
    assert res2["maps"]["ours"] == res["maps"]["ours"]
    assert res2["ablations"]["wrinkle_maps"]["ours"] == res["ablations"]["wrinkle_maps"]["ours"]
    assert res2["ablations"]["static_textures"] == res["ablations"]["static_textures"]


def test_another_protocol_in_the_same_folder_is_refused(micro, capsys):
    out, _ = micro
    assert main(["eval", "tiny", "--out", str(out), *(a for s in [*MICRO, "seed=5"] for a in ("--set", s))]) == 2
    err = capsys.readouterr().err
    assert "holds a protocol run with another config (seed: 0 -> 5); use a new --out" in err, err


def test_a_finished_step_with_another_config_is_refused(micro, tmp_path, capsys):
    """A training or baseline folder is reused only for the config the protocol gives it: a finished
    ``train/ours`` copied into a protocol whose asset config differs is refused before anything runs."""
    import shutil

    from diffcap.core.runfolder import RunFolder
    from diffcap.evaluation.protocol import load_protocol

    out, _ = micro
    new = tmp_path / "other"
    sets = [*(s.replace("'schedule.stage1_steps=6'", "'schedule.stage1_steps=7'") for s in MICRO),
            f"data.performer={out / 'performer'}", f"data.training_set={out / 'dataset'}"]
    cfg = load_protocol("tiny", sets)
    RunFolder(new, "evaluation", cfg, cfg.seed, resumable=True)  # a protocol run that has not got far yet
    shutil.copytree(out / "train" / "ours", new / "train" / "ours")
    stamp = (new / "train/ours/last.pt").stat().st_mtime_ns
    args = ["eval", "tiny", "--out", str(new)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "holds a run with another config (schedule.stage1_steps: 6 -> 7), which this protocol would not make" in err, err
    assert (new / "train/ours/last.pt").stat().st_mtime_ns == stamp


def test_a_baseline_folder_with_another_seed_is_refused(tmp_path):
    """A baseline's seed lives only in its manifest: the reuse check reads it there."""
    from diffcap.core.errors import ConfigError
    from diffcap.core.runfolder import RunFolder
    from diffcap.evaluation.baselines import LaineConfig
    from diffcap.evaluation.run import _same_config

    c = LaineConfig()
    RunFolder(tmp_path / "laine", "evaluation.baseline.laine", c, 0).finish()
    _same_config(tmp_path / "laine", c, 0)
    with pytest.raises(ConfigError, match=r"holds a run with another seed \(0 -> 1\), which this protocol would not make"):
        _same_config(tmp_path / "laine", c, 1)


@pytest.mark.slow
def test_rerun_resumes(micro):
    out, res = micro
    stamp = (out / "train/ours/last.pt").stat().st_mtime_ns, (out / "baselines/laine/model.pt").stat().st_mtime_ns
    res2 = _run(out)  # everything trained is reused, the measurements repeat
    assert ((out / "train/ours/last.pt").stat().st_mtime_ns, (out / "baselines/laine/model.pt").stat().st_mtime_ns) == stamp
    assert _numbers(res2) == _numbers(res)


def test_bad_protocol_values_are_one_line_errors(tmp_path, capsys):
    assert main(["eval", "tiny", "--out", str(tmp_path / "x"), "--set", "relight.methods=['nope']"]) == 2
    assert "unknown ['nope']" in capsys.readouterr().err
    assert main(["eval", "nonexistent", "--out", str(tmp_path / "y")]) == 2


@pytest.mark.slow
def test_tiny_protocol_end_to_end(tmp_path):
    assert main(["eval", "tiny", "--out", str(tmp_path / "tiny")]) == 0
    res = json.loads((tmp_path / "tiny" / "results.json").read_text())
    _check_tables_and_figures(tmp_path / "tiny", res, RELIT)
    assert res["performer"]["frames"] == 96 and len(res["split"]["test_frames"]) == 24  # 3 segments of 8
    assert res["ablations"]["pose_augmentation"]["ours"]["frame_pairs"] == 21
    # the trained asset and the baselines beat the mean shape on the held-out segments
    t = res["table2"]
    assert t["ours"]["geo_rmse"] < t["mean_shape"]["geo_rmse"]
    assert t["laine"]["geo_rmse"] < t["mean_shape"]["geo_rmse"]
