"""The re-implemented baselines learn from their training frames (they do not collapse to the mean).

On a toy-performer training set at the tiny sizes: DAM's VAE reconstructs the fit frames' geometry
far better than the mean shape (with raw-unit losses its geometry term, ~1e-4, was dwarfed by the
texture and KL terms and the VAE decoded the mean shape), and the Laine network's standardised
input and PCA output let it beat the mean shape on the fit frames.
"""
import numpy as np
import pytest
import torch

from diffcap.evaluation import baselines as B


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from diffcap.asset.data import AssetData
    from diffcap.core import mitsuba_env
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.layout import TrainingSet
    from diffcap.dataset.toy import ToyPerformer

    mitsuba_env.init("rgb")
    out = tmp_path_factory.mktemp("toyset_baselines")
    build_from_truth(ToyPerformer(n_frames=24, segment_length=4, seed=3), out, BuildConfig(spp=2))
    torch.set_num_threads(1)
    return AssetData(TrainingSet.open(out), 32, 16, 32)


@torch.no_grad()
def _rmse(pred, data, idx) -> float:
    return float(np.mean([float(B.masked_rmse(pred(data.images[idx, v], idx, v), data.geometry[idx],
                                              data.geometry_mask[idx])) for v in range(len(data.views))]))


def _mean_shape(data, fit):
    m = data.geometry[fit].mean(0, keepdim=True)
    return lambda img, idx, v: m.expand(len(img), -1, -1, -1)


def test_dam_vae_reconstructs_geometry_better_than_the_mean_shape(data, tmp_path):
    fit, _, _ = B.split_indices(data)
    net, _ = B.train_dam(data, B.DAMConfig(vae_steps=150, encoder_steps=2, eval_interval=1), 0, tmp_path / "c.csv")
    vae = lambda img, idx, v: net.decode(net.encode(data.geometry[idx], data.textures[idx])[0], net.views[idx, v])[0]  # noqa: E731
    assert _rmse(vae, data, fit) < 0.5 * _rmse(_mean_shape(data, fit), data, fit)
    assert float(net.geo_scale) == pytest.approx(_rmse(_mean_shape(data, fit), data, fit), rel=1e-5)


def test_laine_standardises_its_input_and_fits_its_frames(data, tmp_path):
    fit, _, _ = B.split_indices(data)
    net, meta = B.train_laine(data, B.LaineConfig(pca=8, steps=300, eval_interval=300), 0, tmp_path / "c.csv")
    x = (data.images[fit].flatten(0, 1) - net.img_mean) / net.img_std
    assert abs(float(x.mean())) < 1e-4 and float(x.std()) == pytest.approx(1.0, rel=1e-3)
    assert _rmse(lambda img, idx, v: net(img), data, fit) < 0.7 * _rmse(_mean_shape(data, fit), data, fit)
