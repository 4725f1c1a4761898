"""The GPU path (marker ``gpu``, deselected by default; run with ``-m gpu`` on a machine with CUDA):
the fast renderer in ``cuda_ad_rgb`` against ``llvm_ad_rgb``, the fused recovery kernels on
``drjit.cuda`` against the numpy reference, and training on a CUDA torch device against the CPU.

Every test skips cleanly where CUDA is absent. The tolerances are the CPU tests' own
(tests/test_recover_fused.py) or float32 rounding; they have not yet run on a GPU here (no device).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

pytestmark = pytest.mark.gpu


@pytest.fixture(scope="session")
def cuda_env():
    """diffcap.core.mitsuba_env where a CUDA device and the cuda_ad_rgb variant exist (else skip, before
    any other fixture renders anything)."""
    return _need_cuda_variant()


def _need_cuda_variant():
    from diffcap.core import mitsuba_env

    if not mitsuba_env.has_cuda():
        pytest.skip("no CUDA device (nvidia-smi lists no GPU)")
    import mitsuba as mi

    if "cuda_ad_rgb" not in mi.variants():
        pytest.skip("this Mitsuba build has no cuda_ad_rgb variant")
    return mitsuba_env


def test_fast_renderer_cuda_matches_llvm():
    """Same scene, pixel centres and one sample (no jitter): the two backends agree to float32 rounding,
    on both LED paths."""
    mitsuba_env = _need_cuda_variant()
    from diffcap.capture.content import sphere_content
    from diffcap.capture.materials import SurfaceMaterial
    from diffcap.stage.config import SubframeSpec
    from diffcap.stage.dome import load_dome

    dome = load_dome("fastage_small")
    cam = dome.camera("hs00").scaled(64 / 4096)
    specs = [SubframeSpec("full", "both"), SubframeSpec("gx", "lat"), SubframeSpec("gzc", "lon")]
    content = sphere_content(SurfaceMaterial(albedo=(0.5, 0.4, 0.3), specular=1.0, roughness=0.2), radius=0.1)
    out = {}
    for backend in ("llvm", "cuda"):
        mi = mitsuba_env.init("rgb", backend=backend)
        assert mi.variant() == f"{backend}_ad_rgb"
        from diffcap.capture.fast import FastRenderer

        out[backend] = [FastRenderer(dome, cam, content, spp=3, pixel_centres=True, led_sampling=ls).render(specs, gt=True)
                        for ls in ("all", "unit")]
    mitsuba_env.init("rgb", backend="llvm")
    for a, b in zip(out["llvm"], out["cuda"]):
        np.testing.assert_array_equal(a["gt"]["part"], b["gt"]["part"])
        for part in ("diffuse", "specular"):
            for k, x in a[part].items():
                np.testing.assert_allclose(b[part][k], x, rtol=1e-3, atol=1e-5 * float(x.max()), err_msg=f"{part} {k}")


def test_fused_merge_on_cuda_matches_numpy(cuda_env, sphere_views, dome, monkeypatch):
    """The UV merge kernels on drjit.cuda against the numpy reference, with the CPU test's tolerances."""
    from test_recover_fused import _assert_close, _both

    from diffcap.recover.photometric import fused
    from diffcap.recover.photometric import samples as core

    monkeypatch.setenv("DIFFCAP_BACKEND", "cuda")
    if not fused.uses_cuda():
        pytest.skip("Dr.Jit has no CUDA backend here")
    mesh, views = sphere_views
    ctx = core.Context.build(dome, core.RecoveryConfig(specular_model="uniform", shadowing=False))
    assert fused.implements(ctx.cfg), "the kernels must implement this config, else both sides run numpy"
    a, b = _both(views, mesh, ctx)
    _assert_close(a, b, max_deg=0.2, rel=2e-3)


def test_training_steps_on_cuda_match_cpu(tmp_path):
    """A few steps of the tiny preset on a toy set: the CUDA run's losses follow the CPU run's."""
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("torch has no CUDA device")
    from diffcap.asset.train import load_config, train
    from diffcap.core import mitsuba_env
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.toy import ToyPerformer

    mitsuba_env.init("rgb")
    data = tmp_path / "set"
    build_from_truth(ToyPerformer(n_frames=12, segment_length=4, seed=3), data, BuildConfig(spp=4))
    micro = ["schedule.stage1_steps=6", "schedule.stage2_steps=4", "schedule.stage3_steps=4",
             "schedule.eval_interval=3", "schedule.log_interval=1", "optim.batch_size=2"]
    losses = {}
    for dev in ("cpu", "cuda"):
        train(load_config("tiny", micro + [f"device='{dev}'"]), data, tmp_path / dev)
        losses[dev] = np.asarray(_loss_column(tmp_path / dev), np.float64)
    assert len(losses["cpu"]) == len(losses["cuda"]) > 0
    np.testing.assert_allclose(losses["cuda"], losses["cpu"], rtol=1e-2)


def _loss_column(run):
    import csv

    with open(os.path.join(run, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    return [float(r["loss"]) for r in rows if r.get("loss", "") != ""]
