"""spconv 2.x backend (CUDA). Each of our conv modules gets a twin spconv module that shares its weight
Parameter; kernel maps are reused through spconv's ``indice_key`` named after the resolution level.
"""
from __future__ import annotations

import spconv.pytorch as spconv

from deltaflow.ops.sparse_tensor import SparseTensor

_CLASSES = {
    ("subm", 3): spconv.SubMConv3d, ("subm", 4): spconv.SubMConv4d,
    ("down", 3): spconv.SparseConv3d, ("down", 4): spconv.SparseConv4d,
    ("up", 3): spconv.SparseInverseConv3d, ("up", 4): spconv.SparseInverseConv4d,
}


def _key(kind: str, level) -> str:
    return f"{kind}_" + "x".join(str(v) for v in level)


def _twin(module, kind: str, ndim: int, indice_key: str | None):
    twin = module.__dict__.get("_spconv_twin")
    if twin is None:
        cls = _CLASSES[(kind, ndim)]
        c_in, c_out = module.weight.shape[-1], module.weight.shape[0]
        kw = dict(kernel_size=module.kernel_size, bias=module.bias is not None, indice_key=indice_key,
                  algo=spconv.ConvAlgo.Native)
        if kind == "down":
            kw["stride"] = module.stride
            kw["padding"] = getattr(module, "padding", 0)
        twin = cls(c_in, c_out, **kw).to(module.weight.device)
        module.__dict__["_spconv_twin"] = twin  # not a registered submodule: no duplicate state_dict keys
    twin.weight = module.weight
    if module.bias is not None:
        twin.bias = module.bias
    return twin


class SpconvBackend:
    name = "spconv"

    def _spconv_tensor(self, x: SparseTensor):
        st = x.backend_state
        if st is None:
            st = spconv.SparseConvTensor(x.features, x.coords.int().contiguous(), list(x.spatial_shape),
                                         x.batch_size)
        return st.replace_feature(x.features)

    def _wrap(self, st, x: SparseTensor, level) -> SparseTensor:
        return SparseTensor(st.features, st.indices.long(), tuple(st.spatial_shape), x.batch_size, level,
                            x.cache, st)

    def subm_conv(self, module, x: SparseTensor) -> SparseTensor:
        twin = _twin(module, "subm", len(x.spatial_shape), _key("subm" + "".join(map(str, module.kernel_size)), x.level))
        return self._wrap(twin(self._spconv_tensor(x)), x, x.level)

    def strided_conv(self, module, x: SparseTensor) -> SparseTensor:
        level = tuple(l * s for l, s in zip(x.level, module.stride))
        twin = _twin(module, "down", len(x.spatial_shape), _key("down", level))
        return self._wrap(twin(self._spconv_tensor(x)), x, level)

    def inverse_conv(self, module, x: SparseTensor) -> SparseTensor:
        twin = _twin(module, "up", len(x.spatial_shape), _key("down", x.level))
        fine = tuple(l // s for l, s in zip(x.level, module.stride))
        return self._wrap(twin(self._spconv_tensor(x)), x, fine)
