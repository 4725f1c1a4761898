"""The demo's closing summary reads the metrics files its steps wrote (a crash there would come
after every step had run, so a demo run would end in a traceback)."""
from __future__ import annotations

import json

from diffcap.demo import _print_metrics


def test_summary_prints_every_block(tmp_path, capsys):
    g = tmp_path / "validate_geometry" / "geometry"
    g.mkdir(parents=True)
    (g / "geometry_metrics.json").write_text(json.dumps(
        {"summary": {"mean_mm": 2.5, "p95_mm": 5.0}, "pose_error": [{"rot_err_deg": 0.25}, {"rot_err_deg": 0.75}]}))
    frame = {"merged": {"normal_tangent_deg": {"mean": 8.0}, "albedo_rel": {"G": {"mean": 0.1}},
                        "specular_rel": {"mean": 0.2}}}
    for name in ("validate", "validate_truth_geometry"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps({"frames": {"0": frame}}))
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "metrics.json").write_text(json.dumps({"test": {
        "geo_rmse_infer": 0.015, "geo_rmse_mean_shape": 0.0156, "tex_l1_infer": 0.04, "tex_l1_neutral": 0.05}}))
    _print_metrics(tmp_path)
    out = capsys.readouterr().out
    assert "face-region vertex error 2.50 mm (p95 5.00 mm), pose error 0.500 deg" in out
    assert "on recovered geometry: normal error  8.00 deg, albedo |rel. error| (G)  10.0 %" in out
    assert "geometry-map RMSE 0.0150 vs mean shape 0.0156; texture L1 0.0400 vs neutral 0.0500" in out
