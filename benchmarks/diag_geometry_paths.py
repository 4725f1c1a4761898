"""Where a trained asset's geometry from images loses, on the *validation* frames only (a diagnostic,
not a speed benchmark; train/README.md, section "Geometry from images at `default`").

    .venv/bin/python benchmarks/diag_geometry_paths.py RUN/best.pt SET

Prints the validation geometry RMSE, as a ratio to the mean training shape's, of:
- the geometry VAE decoding its own latent, with its own pose latent and with the canonical pose
  (what Eq. 19 decodes with), and the latter on the training frames;
- Eq. 19: crop -> E_e -> M_e -> D_g (the trained mapping), mean over the input views;
- ridge regressions from the same expression latents Z_e to Z_g, fit on the training frames (every
  view), at several strengths, with their training-frame ratio beside;
- the validation maps projected on the leading principal components of the training maps (their
  best coefficients, fitted to the validation maps themselves: the floor of any output inside that
  span, as Laine et al.'s output layer is);
- Eq. 19 and the mean shape less their mean residual per texel over the validation frames (fitted
  on those frames, so it also takes up a little of the per-frame error); with the ratio before
  removal, sqrt(before² - after²) is the size of the offset the frames share.
A large gap between Eq. 19 (or the ridge maps) and the VAE says the expression latent, not the
geometry decoder, is what fails to carry to held-out segments. The test frames are not read.
Ratios pool the RMSE over the frames; the Eq. 19 and ridge rows average it over the input views.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from diffcap.asset.data import AssetData, GeometryNorm
from diffcap.asset.infer import load_checkpoint
from diffcap.asset.report import _rmse
from diffcap.dataset.layout import TrainingSet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("set")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[1e-2, 1e-1, 1.0, 10.0, 100.0])
    ap.add_argument("--components", type=int, nargs="+", default=[4, 8, 16, 24])
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, ck = load_checkpoint(a.checkpoint)
    model.eval()
    mc = model.cfg
    norm = GeometryNorm(tuple(ck["norm"]["centre"]), float(ck["norm"]["scale"]))
    d = AssetData(TrainingSet.open(a.set), mc.image_size, mc.geometry_size, mc.texture_size, norm=norm,
                  image_scale=float(ck["image_scale"]))
    tr, va, V = d.train_idx, d.val_idx, len(d.views)
    G, M = d.geometry, d.geometry_mask
    mean = d.train_mean("geometry")
    with torch.no_grad():
        ze = torch.stack([model.expr.encode(d.images[k])["exp"][0] for k in range(len(d.images))])  # (N, V, De)
        eg = model.geom.encode(G)
        zg = eg["geo"][0]
        ms = {"val": _rmse(mean.expand_as(G[va]), G[va], M[va]), "train": _rmse(mean.expand_as(G[tr]), G[tr], M[tr])}

        def ratio(z, idx, split):
            return _rmse(model.geom.decode(z), G[idx], M[idx]) / ms[split]

        print(f"mean shape, val RMSE (normalised): {ms['val']:.5f}")
        print(f"geometry VAE, own pose: {_rmse(model.geom.decode(zg[va], eg['pose'][0][va]), G[va], M[va]) / ms['val']:.3f}")
        print(f"geometry VAE, canonical pose: {ratio(zg[va], va, 'val'):.3f} (training frames {ratio(zg[tr], tr, 'train'):.3f})")
        eq19 = torch.stack([model.geom.decode(model.map(ze[va, v])[0]) for v in range(V)])  # (V, N, 3, G, G)
        print(f"Eq. 19 (trained mapping): {np.mean([_rmse(p, G[va], M[va]) for p in eq19]) / ms['val']:.3f}")
        X = ze[tr].flatten(0, 1).double()
        Y = zg[tr].repeat_interleave(V, 0).double()
        mx, sx, my = X.mean(0), X.std(0).clamp_min(1e-6), Y.mean(0)
        Xs = (X - mx) / sx
        for lam in a.lambdas:
            W = torch.linalg.solve(Xs.T @ Xs + lam * torch.eye(Xs.shape[1], dtype=Xs.dtype), Xs.T @ (Y - my))
            ridge = lambda idx, v: (((ze[idx, v].double() - mx) / sx) @ W + my).float()  # noqa: E731
            rv = np.mean([ratio(ridge(va, v), va, "val") for v in range(V)])
            rt = np.mean([ratio(ridge(tr, v), tr, "train") for v in range(V)])
            print(f"ridge Z_e -> Z_g, lambda {lam:g}: val {rv:.3f} (training frames {rt:.3f})")
        T = ((G[tr] - mean) * M[tr]).flatten(1).double()
        Vh = torch.linalg.svd(T, full_matrices=False)[2]
        Q = ((G[va] - mean) * M[va]).flatten(1).double()
        for k in a.components:
            B = Vh[:min(k, len(Vh))]
            P = mean + (Q @ B.T @ B).float().view_as(G[va])
            print(f"training maps' {len(B)} leading principal components, val maps projected: {_rmse(P, G[va], M[va]) / ms['val']:.3f}")
        for name, P in (("Eq. 19", eq19), ("mean shape", mean.expand_as(G[va])[None])):
            off = ((P - G[va]) * M[va]).sum((0, 1)) / (M[va].sum(0) * len(P)).clamp_min(1)  # per texel, over frames
            print(f"{name} less its mean validation residual: "
                  f"{np.mean([_rmse(p - off, G[va], M[va]) for p in P]) / ms['val']:.3f} "
                  f"(with it {np.mean([_rmse(p, G[va], M[va]) for p in P]) / ms['val']:.3f})")


if __name__ == "__main__":
    main()
