"""``diffcap_normalmap``: Mitsuba's ``normalmap`` with the Stokes frames of the nested BSDF fixed.

Mitsuba 3.9.1's ``normalmap`` evaluates the nested BSDF in the perturbed shading frame and
returns its Mueller matrix unchanged, but that matrix refers to the implicit Stokes bases of the
*perturbed* local directions, while the integrator converts it to world space with the
*unperturbed* frame. Intensities of unpolarized light are right; polarized light is not: on a
normal-mapped pplastic quad lit by one polarized LED the cross-polarized specular leaked ~17x
(measured in tests/test_capture_fast.py), which would spoil the cross/parallel reference images.
This wrapper rotates the nested Mueller matrix from those bases to the unperturbed frame's
(``mueller.rotate_mueller_basis``) and otherwise copies ``normalmap`` (frame from the texture,
``flip_invalid_normals``, the terminator shadowing term of Conty Estevez et al. 2019).

Registered explicitly by :func:`register` (polarized variants only, radiance transport); the
reference renderer uses it for every normal-mapped material.
"""
from __future__ import annotations

_REGISTERED: set[str] = set()


def register() -> None:
    """Register the plugin for the active (polarized) variant; idempotent."""
    import mitsuba as mi

    v = mi.variant()
    if v in _REGISTERED:
        return
    mi.register_bsdf("diffcap_normalmap", lambda props: _make(mi)(props))
    _REGISTERED.add(v)


def _make(mi):
    import drjit as dr

    class PolarizedNormalMap(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.nested = props["nested"]
            self.normalmap = props["normalmap"]
            self.flip = bool(props.get("flip_invalid_normals", True))
            self.shadowing = bool(props.get("use_shadowing_function", True))
            self.m_components = [self.nested.flags(i) for i in range(self.nested.component_count())]
            self.m_flags = self.nested.flags()

        def _frame(self, si, active):
            n = self.normalmap.eval_3(si, active) * 2.0 - 1.0
            n = mi.Vector3f(n.x, n.y, n.z)
            if self.flip:
                flip = mi.Frame3f.cos_theta(si.wi) * dr.dot(si.wi, n) <= 0.0
                n = dr.select(flip, mi.Vector3f(-n.x, -n.y, n.z), n)
            fl = mi.Frame3f(dr.normalize(n))
            fl.s = dr.normalize(mi.Vector3f(1, 0, 0) - fl.n * fl.n.x)
            fl.t = dr.cross(fl.n, fl.s)
            fw = mi.Frame3f(si.to_world(fl.s), si.to_world(fl.t), si.to_world(fl.n))
            return fl, fw

        def _perturbed(self, si, active):
            fl, fw = self._frame(si, active)
            psi = mi.SurfaceInteraction3f(si)
            psi.sh_frame = fw
            psi.wi = fl.to_local(si.wi)
            return fl, psi

        def _fix(self, M, fl, wo, wo_p, wi, wi_p):
            """Nested Mueller matrix (perturbed bases) -> bases of the unperturbed local frame."""
            sb = mi.mueller.stokes_basis
            return mi.mueller.rotate_mueller_basis(M, -wo, fl.to_world(sb(-wo_p)), sb(-wo),
                                                   wi, fl.to_world(sb(wi_p)), sb(wi))

        def _shadow(self, fl, wo):
            a2 = dr.minimum(0.125 * mi.Frame3f.tan_theta_2(fl.n), 1.0)
            return 2.0 / (1.0 + dr.sqrt(1.0 + a2 * mi.Frame3f.tan_theta_2(wo)))

        def eval(self, ctx, si, wo, active=True):
            fl, psi = self._perturbed(si, active)
            wo_p = fl.to_local(wo)
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(wo_p) > 0.0)
            M = self._fix(self.nested.eval(ctx, psi, wo_p, active), fl, wo, wo_p, si.wi, psi.wi)
            if self.shadowing:
                M = M * self._shadow(fl, wo)
            return dr.select(active, M, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            fl, psi = self._perturbed(si, active)
            wo_p = fl.to_local(wo)
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(wo_p) > 0.0)
            return dr.select(active, self.nested.pdf(ctx, psi, wo_p, active), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            fl, psi = self._perturbed(si, active)
            bs, w = self.nested.sample(ctx, psi, sample1, sample2, active)
            wo = fl.to_world(bs.wo)
            ok = active & (mi.Frame3f.cos_theta(bs.wo) * mi.Frame3f.cos_theta(wo) > 0.0)
            w = self._fix(w, fl, wo, bs.wo, si.wi, psi.wi)
            if self.shadowing:
                w = w * self._shadow(fl, wo)
            bs.wo = wo
            bs.pdf = dr.select(ok, bs.pdf, 0.0)
            return bs, dr.select(ok, w, 0.0)

        def traverse(self, callback):
            pass

        def to_string(self):
            return "PolarizedNormalMap[]"

    return PolarizedNormalMap
