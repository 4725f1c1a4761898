"""Photometric recovery (Sec. 4.1): per-sample math (:mod:`.samples` over :mod:`.separation`,
:mod:`.normals`, :mod:`.albedo`), subframe alignment (:mod:`.flow`), per-view stacks (:mod:`.views`),
the UV merge (:mod:`.uvmerge`, compiled as Dr.Jit kernels in :mod:`.fused`), the tangent bake
(:mod:`.tangent`) and the run over a capture folder (:mod:`.pipeline`)."""
