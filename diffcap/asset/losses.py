"""Loss terms of Sec. 5 (Eqs. 6-10, 12-13, 15-16, 18), one function per network.

Conventions: ``l1`` is the mean absolute difference; for images and geometry maps ``l2`` is the
paper's ||.||_2 taken per sample as a root-mean-square (sqrt(mean of squares + 1e-8), averaged
over the batch), which keeps terms on the scale of the data; masks select geometry-map texels on
the mesh. Distances between latents (L_cyc, L_exp, L_view, L_geo, L_pos, L_map) are mean squared
errors: a root there has an unbounded gradient at zero that collapsed the encoders to constants. Every function
returns a dict of *unweighted* terms; :func:`weighted_total` applies :class:`LossWeights`.

Geometry and texture reconstructions are measured in *standardised* units: divided by the
VAE's ``offset_scale`` / ``wrinkle_scale`` (RMS of the training frames' departure from the
template / neutral). In raw units a texture residual is ~1e-3, so L_rec (~1e-3) was dwarfed by
the latent-space terms (L_cyc, KL, O(1) units): L_cyc, which a constant latent satisfies
exactly, collapsed the texture encoder and the VAE decoded one mean wrinkle map for every frame
(held-out texture L1 no better than the neutral's). Standardised, L_rec is O(1) as well.

The texture's L_rec is L1 plus ``tex_sq`` times the mean squared standardised residual
(:func:`texture_error`). Measured (train/README.md, section "Texture loss"): with L1 alone the
``default`` preset's texture VAE (128² stacks, five levels) stayed at the neutral (0.996-1.018x
its validation L1) in five of the seven runs measured on three sets, and left it (0.82x, 0.87x) in
two; ``tiny``'s (32², three levels) reached 0.71-0.72x on the two sets it was tried on. L1's
gradient has the same size at every texel whatever its error, so the wrinkles, large residuals on
few texels, weigh no more than the many small ones; the squared term weighs each texel by its
error. With it, at the preset's learning rate, the 128² VAE left the neutral in every run made
(0.73-0.86x after 300 steps of the VAE alone, 0.82x at the end of a whole run). ``tiny`` keeps L1
alone.

Two departures from the printed equations, where they cannot mean what they say:
- Eq. 8 reconstructs I^{t,j} from (Z_e^{t,j}, Z_v^{s,i}), which carries view i; we use
  (Z_e^{t,i}, Z_v^{t,j}) (expression swapped across views), the swap that can reconstruct I^{t,j}.
- Eq. 12 compares Z_g^{t,a} with Z_g^{s,a} for both L_geo and L_pos; following Fig. 8 ("same
  geometry latent for the same expression, same pose latent for the same pose") we use
  L_geo = l2(Z_g^{t,a}, Z_g^{t,b}) and L_pos = l2(Z_p^{t,a}, Z_p^{s,a}); L_cro mirrors Eq. 8.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .nets import kl_divergence, reparameterize


@dataclass(frozen=True)
class LossWeights:
    """Balancing weights (the paper omits them; these defaults are ours)."""

    rec: float = 1.0
    """Reconstruction (L_rec) of every VAE."""
    cyc: float = 0.1
    """Cycled-latent consistency (L_cyc)."""
    exp: float = 0.5
    """Expression latent agreement across views (L_exp)."""
    view: float = 0.5
    """View latent agreement across frames (L_view)."""
    geo: float = 0.5
    """Geometry latent agreement across augmentations (L_geo)."""
    pos: float = 0.5
    """Pose latent agreement across close frames (L_pos)."""
    cro: float = 1.0
    """Cross reconstructions (L_cro, expression and geometry)."""
    kl: float = 1e-3
    """KL divergence of every VAE latent to N(0, I)."""
    map: float = 1.0
    """Latent mapping (L_map)."""
    e2e: float = 1.0
    """Stage 3: geometry decoded from the mapped latents vs truth (end to end from the crops)."""
    e2e_tex: float = 1.0
    """Stage 3: textures decoded from the mapped latents vs truth."""
    render: float = 0.0
    """Stage 3: differentiable-render L1 against the crops (0 = off)."""
    tex_sq: float = field(default=0.0, metadata={"absent": 0.0})  # before it existed: L1 alone
    """Not a term weight: the texture L_rec (and the stage-3 e2e_tex term) is L1 + tex_sq x the mean
    squared residual, both standardised (:func:`texture_error`; 0 = L1 alone)."""

    def __post_init__(self):
        bad = [f"{k}={v!r}" for k, v in vars(self).items() if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0)]
        if bad:
            raise ValueError(f"loss weights must be finite and >= 0: {', '.join(bad)}")


TERM_WEIGHT = {"rec": "rec", "cyc": "cyc", "exp": "exp", "view": "view", "geo": "geo", "pos": "pos",
               "cro": "cro", "kl": "kl", "map": "map", "e2e": "e2e", "e2e_tex": "e2e_tex", "render": "render"}


def l1(a, b):
    return (a - b).abs().mean()


def l2(a, b, mask=None):
    d2 = (a - b) ** 2
    if mask is not None:
        d2 = d2 * mask
        n = mask.flatten(1).sum(1).clamp_min(1.0) * (a.shape[1] if a.ndim == 4 else 1)
        ms = d2.flatten(1).sum(1) / n
    else:
        ms = d2.flatten(1).mean(1)
    return torch.sqrt(ms + 1e-8).mean()


def mse(a, b):
    """Mean squared difference (latent distances: a root would pull latents together with an
    unbounded gradient near zero and collapse the encoders)."""
    return ((a - b) ** 2).mean()


def weighted_total(terms: dict[str, torch.Tensor], w: LossWeights) -> torch.Tensor:
    """Sum of terms, each scaled by the weight named by its prefix (``"tex.rec"`` -> ``w.rec``)."""
    total = 0.0
    for k, v in terms.items():
        total = total + getattr(w, TERM_WEIGHT[k.split(".")[-1]]) * v
    return total


def expression_terms(vae, I_ti, I_tj, I_si, sample: bool = True) -> dict[str, torch.Tensor]:
    """Eqs. 6-10 + KL for a triplet of crops (B, 3, S, S): frame t views i, j; frame s view i."""
    enc = [vae.encode(x) for x in (I_ti, I_tj, I_si)]
    ze = [reparameterize(*e["exp"], sample) for e in enc]
    zv = [reparameterize(*e["view"], sample) for e in enc]
    imgs = (I_ti, I_tj, I_si)
    rec = [vae.decode(ze[k], zv[k]) for k in range(3)]
    cyc = 0.0
    for k in range(3):
        e2 = vae.encode(rec[k])
        cyc = cyc + mse(e2["exp"][0], enc[k]["exp"][0]) + mse(e2["view"][0], enc[k]["view"][0])
    cro = (l1(vae.decode(ze[0], zv[2]), I_ti) + l1(vae.decode(ze[0], zv[1]), I_tj)
           + l1(vae.decode(ze[2], zv[0]), I_si))
    kl = sum(kl_divergence(*e["exp"]) + kl_divergence(*e["view"]) for e in enc) / 3
    return {"expr.rec": sum(l1(r, x) for r, x in zip(rec, imgs)) / 3, "expr.cyc": cyc / 3,
            "expr.exp": mse(enc[0]["exp"][0], enc[1]["exp"][0]), "expr.view": mse(enc[0]["view"][0], enc[2]["view"][0]),
            "expr.cro": cro / 3, "expr.kl": kl}


def geometry_terms(vae, G_ta, G_tb, G_sa, M_t, M_s, sample: bool = True) -> dict[str, torch.Tensor]:
    """Eqs. 12-13 + KL: frame t under augmentations a, b and close frame s under a, (B, 3, G, G);
    masks M_t, M_s (B, 1, G, G)."""
    enc = [vae.encode(x) for x in (G_ta, G_tb, G_sa)]
    zg = [reparameterize(*e["geo"], sample) for e in enc]
    zp = [reparameterize(*e["pose"], sample) for e in enc]
    maps, masks = (G_ta, G_tb, G_sa), (M_t, M_t, M_s)
    rec = [vae.decode(zg[k], zp[k]) for k in range(3)]
    cyc = 0.0
    for k in range(3):
        e2 = vae.encode(rec[k] * masks[k])
        cyc = cyc + mse(e2["geo"][0], enc[k]["geo"][0]) + mse(e2["pose"][0], enc[k]["pose"][0])
    u = vae.offset_scale
    cro = (l2(vae.decode(zg[0], zp[2]), G_ta, M_t) + l2(vae.decode(zg[0], zp[1]), G_tb, M_t)
           + l2(vae.decode(zg[2], zp[0]), G_sa, M_s)) / u
    kl = sum(kl_divergence(*e["geo"]) + kl_divergence(*e["pose"]) for e in enc) / 3
    return {"geom.rec": sum(l2(r, x, m) for r, x, m in zip(rec, maps, masks)) / (3 * u), "geom.cyc": cyc / 3,
            "geom.geo": mse(enc[0]["geo"][0], enc[1]["geo"][0]), "geom.pos": mse(enc[0]["pose"][0], enc[2]["pose"][0]),
            "geom.cro": cro / 3, "geom.kl": kl}


def texture_error(rec, T, scale, sq: float = 0.0):
    """Texture reconstruction error in units of ``scale`` (the VAE's ``wrinkle_scale``): the mean
    absolute standardised residual, plus ``sq`` x its mean square (module doc)."""
    if not sq:
        return l1(rec, T) / scale
    e = (rec - T) / scale
    return e.abs().mean() + sq * e.pow(2).mean()


def texture_terms(vae, T, sample: bool = True, sq: float = 0.0) -> dict[str, torch.Tensor]:
    """Eqs. 14-16 + KL for stacks (B, 7, T, T); L_rec (:func:`texture_error`, weight ``sq`` on its
    squared part) in units of ``vae.wrinkle_scale``."""
    mu, lv = vae.encode(T)["tex"]
    rec = vae.decode(reparameterize(mu, lv, sample))
    mu2 = vae.encode(rec)["tex"][0]
    return {"tex.rec": texture_error(rec, T, vae.wrinkle_scale, sq), "tex.cyc": mse(mu2, mu),
            "tex.kl": kl_divergence(mu, lv)}


def mapping_terms(mapping, ze, zg, zt) -> dict[str, torch.Tensor]:
    """Eq. 18: mapped latents vs encoded ones (B, D), in the units of ``mapping.z_scale``."""
    pg, pt = mapping(ze)
    return {"map.map": mse(mapping.standardised(pg, pt), mapping.standardised(zg, zt))}
