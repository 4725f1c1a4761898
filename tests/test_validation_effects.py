"""diffcap.validation.effects and the report's effects section.

- the report states each effect's contribution: the subsurface rows with Ma et al.'s claim checked
  against the numbers, and the inter-reflection rows per region;
- (slow) inter-reflection in the reference renderer on the ICT head (performer_tiny, frontal camera at
  1/128, 1 spp, max_depth 4 vs 2): the nose gains light and its recovered normals turn, the forehead
  neither (measured: nose +6.2 % light, normals turn 2.3 deg; forehead 0.0 %, 0.00 deg; all skin +1.0 %,
  output-normal error 0.55 -> 1.31 deg).
"""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.validation.validate import effects_markdown


def _sss(d, s):
    return [{"mfp_x_skin1": k, "diffuse_normal_g_deg": {"mean": a}, "diffuse_normal_r_deg": {"mean": a + 1.0},
             "specular_normal_deg": {"mean": b}} for k, a, b in zip((0.0, 1.0, 4.0), d, s)]


def test_effects_section_states_contributions_and_checks_the_claim():
    ir = [{"region": "nose", "pixels": 12, "extra": 0.0618, "error_direct": 0.14, "error_deep": 2.42, "change": 2.31,
           "camera": "hs00", "frame": 0, "spp": 4, "depth": 4}]
    md = "\n".join(effects_markdown({"sweeps": {"subsurface": _sss((6.0, 9.6, 18.4), (4.7, 4.8, 5.9))},
                                     "interreflection": ir}))
    assert "| 1 x | 9.60 | 10.60 | 4.80 |" in md
    assert "Diffuse (G) 6.00 -> 18.40 deg, specular 4.70 -> 5.90 deg" in md and "the claim holds here." in md
    assert "| nose | 12 | 6.18 % | 0.14 | 2.42 | 2.31 |" in md
    blurred_specular = "\n".join(effects_markdown({"sweeps": {"subsurface": _sss((6.0, 7.0, 8.0), (4.0, 6.0, 9.0))}}))
    assert "the claim does not hold here." in blurred_specular
    assert effects_markdown({}) == []


def test_bars_figure_is_written(tmp_path):
    from diffcap.validation import figures as fg

    p = tmp_path / "b.png"
    fg.bars(p, ["nose", "skin"], {"a": [1.0, 2.0], "b": [1.5, 2.5]}, "deg", "title")
    import cv2

    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400


@pytest.mark.slow
def test_interreflection_lights_and_turns_the_nose_not_the_forehead(tmp_path, mi_rgb, ict_model):
    from diffcap.capture.content import performer_source
    from diffcap.cli import main
    from diffcap.performer.run import PerformerRun
    from diffcap.recover.cli import load_eval_preset
    from diffcap.recover.photometric.samples import Context
    from diffcap.stage.dome import load_dome
    from diffcap.validation.effects import interreflection_normals

    assert main(["synth", "performer", "performer_tiny", "--out", str(tmp_path / "perf"), "--frames", ":1"]) == 0
    run = PerformerRun.open(tmp_path / "perf")
    dome = load_dome("fastage_small")
    cam = dome.cameras_of("high_speed")[0].scaled(1 / 128)
    cfg, _ = load_eval_preset("photometric_head", [])
    ctx = Context.build(dome, cfg.recovery)
    mesh = run.mesh_at(0.0)
    rows = {r.region: r for r in interreflection_normals(dome, cam, performer_source(run)(0.0), mesh,
                                                         mesh.positions[np.asarray(run.model.landmarks)], ctx, spp=1)}
    nose, forehead, skin = rows["nose"], rows["forehead"], rows["skin"]
    assert nose.pixels >= 5 and forehead.pixels >= 5
    assert nose.extra > 0.03 and forehead.extra < 0.005
    assert nose.change > 1.0 and forehead.change < 0.2
    assert 0.003 < skin.extra < 0.03
    assert skin.error_deep > skin.error_direct + 0.3
