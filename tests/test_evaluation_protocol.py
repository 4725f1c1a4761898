"""``diffcap eval``: a protocol end to end on a micro-sized variant of ``protocol_tiny``.

The default suite runs the micro variant (~40 s of CPU) and checks every table and figure, then a
second run from scratch on the same training set must give the same numbers (deterministic for a
seed); the ``slow`` tests rerun into the same folder (resume: nothing retrained) and run the full
tiny protocol (about 5 min of CPU).
"""
import json

import pytest

from diffcap.cli import main

MICRO = ["data.frames=12", "asset.overrides=['schedule.stage1_steps=6','schedule.stage2_steps=4',"
         "'schedule.stage3_steps=4','schedule.eval_interval=4','optim.batch_size=2']",
         "laine.steps=6", "laine.eval_interval=3", "lombardi.vae_steps=4", "lombardi.encoder_steps=6",
         "lombardi.eval_interval=3", "relight.frames=1", "relight.size=20", "relight.spp=4",
         "relight.envmap_height=8", "ablation.novel_views=[[50.0, 0.0]]", "ablation.crop_texels=32"]

FIGURES = ["fig19_geometry_rmse_per_frame.png", "table2_geometry_rmse.png", "geometry_first_test_frame.png",
           "ablation_view_disentanglement.png", "ablation_pose_jitter.png", "ablation_wrinkle_maps_crops.png",
           "relit_grid_ours.png"]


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


def test_micro_protocol_writes_every_table_and_figure(micro):
    out, res = micro
    ratio = res["table2"]["mean_shape"]["geo_rmse_mm"] / res["table2"]["mean_shape"]["geo_rmse"]
    for m in ("ours", "no_disentangle", "no_pose_aug", "laine", "lombardi", "mean_shape"):
        assert res["table2"][m]["geo_rmse"] > 0
        # one normalisation for every method: mm = normalised x (scale in m) x 1000
        assert res["table2"][m]["geo_rmse_mm"] == pytest.approx(res["table2"][m]["geo_rmse"] * ratio, rel=1e-9)
    assert res["table2"]["laine"]["paper"] == 0.015061 and res["table2"]["ours"]["paper"] == 0.010205
    assert len(res["fig19"]["frame_ids"]) == len(res["split"]["test_frames"]) == 4
    rl = res["relit"]
    assert rl["lights"] == ["dome_full", rl["lights"][1], "env_sky", "env_studio", "env_sunset", "point", "area"]
    for m in ("ours", "ours_static_tex", "ours_direct_tex", "laine", "lombardi", "mean_shape"):
        for L in rl["lights"]:
            v = rl["by_light"][m][L]
            assert 0 < v["psnr"] <= 100 and -1 <= v["ssim"] <= 1 and 0 <= v["flip_ldr"] <= 1 and v["flip_hdr"] >= 0
        assert set(rl["by_view"][m]) == {"capture_v00", "novel"}
    ab = res["ablations"]
    assert set(ab["disentanglement"]["geo_rmse_by_view"]["ours"]) == {"train:v00", "train:v01", "train:v02",
                                                                        "novel:az+50_el+0"}
    assert ab["pose_augmentation"]["ours"]["frame_pairs"] == 3
    assert set(ab["wrinkle_maps"]) == {"ours", "ours_direct_tex", "ours_static_tex"}
    for f in FIGURES + [f"relit_{L}_{v}.png" for L in rl["lights"] for v in ("capture_v00", "novel")]:
        assert (out / "figures" / f).stat().st_size > 1000, f
    rep = (out / "report.md").read_text()
    for s in ("small-data numbers", "Table 2", "0.015061", "LPIPS skipped", "Per lighting", "Per view",
              "Without expression/view disentanglement", "rigid jitter", "Fig. 15"):
        assert s in rep, s
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and "results.json" in man["outputs"]
    for sub in ("train/ours", "baselines/laine", "baselines/lombardi"):
        assert json.loads((out / sub / "manifest.json").read_text())["status"] == "complete"


def test_protocol_is_deterministic_for_a_seed(micro, tmp_path):
    """A second run from scratch (same training set, no ablation trainings, to keep it short)
    gives the same numbers for every method it shares with the first."""
    out, res = micro
    keep = ["ours", "laine", "lombardi", "mean_shape"]
    res2 = _run(tmp_path / "again", [f"data.training_set={out / 'dataset'}", "ablation.disentangle=false",
                                     "ablation.pose=false", f"relight.methods={keep}"])
    assert {m: res2["table2"][m] for m in keep} == {m: res["table2"][m] for m in keep}
    for part in ("by_light", "by_view", "overall"):
        for m in keep + ["truth_reseeded"]:
            assert res2["relit"][part][m] == res["relit"][part][m], (part, m)
    assert res2["maps"]["ours"] == res["maps"]["ours"]
    assert res2["ablations"]["wrinkle_maps"] == res["ablations"]["wrinkle_maps"]


def test_another_protocol_in_the_same_folder_is_refused(micro, capsys):
    out, _ = micro
    assert main(["eval", "tiny", "--out", str(out), "--set", "seed=5"]) == 2
    assert "another protocol" in capsys.readouterr().err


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
    # the trained asset and the baselines beat the mean shape on the held-out segments
    t = res["table2"]
    assert t["ours"]["geo_rmse"] < t["mean_shape"]["geo_rmse"]
    assert t["laine"]["geo_rmse"] < t["mean_shape"]["geo_rmse"]
