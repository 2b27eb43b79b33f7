"""Hardware gathers in Inductor's CPU vector kernels, for aflc-gym's compiles only.

Every curve lookup of the core reads four table coefficients at a row that
differs per muscle. Inductor's CPU backend (torch 2.13) emulates such a
vector load lane by lane: it stores the index vector to an array, makes one
scalar load per lane into another and loads that as a vector (16 scalar
loads per coefficient for AVX-512). ATen's ``at::vec::gather`` is the
``vgatherdps`` instruction on AVX2 and AVX-512 (and the same lane loop
elsewhere). With it, one 16-step window of 65 536 muscles ran 1.2x as
fast, with bit-identical results (the two compiles in one process, calls
interleaved; ``aflc-gym speed`` measures whole calls).

The switch is :data:`HARDWARE_GATHERS`, an Inductor custom post-grad pass
that changes no graph: set as ``post_grad_custom_post_pass`` in a compile's
options (:data:`aflc_gym.simulation.KERNEL_OPTIONS`), it turns the gathers
on for that compile and, through its ``uuid``, keys Inductor's cache on this
file. Other compiles in the process get Inductor's code unchanged. The
first compile that runs the pass installs its load into Inductor's C++
backend, so that importing aflc-gym does not import that backend
(0.3-0.7 s).
"""
from __future__ import annotations

import functools
import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import sympy
import torch
from torch._inductor import config
from torch._inductor.custom_graph_pass import CustomGraphPass
from torch.utils._sympy.symbol import SymT, symbol_is_type

__all__ = ["HARDWARE_GATHERS", "HardwareGathers"]


@dataclass(frozen=True)
class HardwareGathers(CustomGraphPass):
    """The compile's switch and cache key (see the module docstring)."""

    def __call__(self, graph: torch.fx.graph.Graph) -> None:
        # The graph is unchanged: only the C++ its loads become. Inductor
        # runs its post-grad passes before it generates code.
        _install()

    def uuid(self) -> str:
        return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()


HARDWARE_GATHERS = HardwareGathers()

_INT32_MAX = 2**31 - 1


def _gather_line(kernel, name: str, index: sympy.Expr) -> str | None:
    """C++ for a hardware gather of float32 buffer ``name`` at ``index`` (the
    kernel's renamed index), or None where a gather does not serve: another
    dtype, a masked or partial vector, or offsets that might not fit int32."""
    from torch._inductor.codegen.cpp_utils import cexpr_index
    from torch._inductor.virtualized import V

    if V.graph.get_dtype(name) != torch.float32 or kernel._load_mask is not None:
        return None
    if kernel.num_elems != kernel.tiling_factor:
        return None  # the loop's tail: rare, and its lanes past the end must not be read
    lane = kernel.itervars[kernel.tiling_idx]
    indirect = [s for s in index.free_symbols if symbol_is_type(s, SymT.TMP)]
    numel = V.graph.get_numel(name)
    if len(indirect) != 1 or lane in index.free_symbols or not (
            isinstance(numel, (int, sympy.Integer)) and int(numel) <= _INT32_MAX):
        return None
    (tmp,) = indirect
    rows = kernel.cse.varname_map[tmp.name]
    scale = sympy.expand(index).coeff(tmp)
    offset = sympy.expand(index - scale * tmp)
    if not (rows.is_vec and scale.is_Integer and tmp not in offset.free_symbols):
        return None
    if rows.dtype == torch.int64:
        rows = f"at::vec::convert<int32_t,1,int64_t,2>({rows})"
    elif rows.dtype != torch.int32:
        return None
    # A table column's entry: ``offset + scale * row``, the row from the vector of rows.
    var = kernel.args.input(name)
    return f"at::vec::gather<4>({var} + {cexpr_index(offset)}, {rows} * at::vec::Vectorized<int32_t>({int(scale)}))"


@functools.cache
def _install() -> None:
    """Wrap Inductor's vector-kernel load: gathers while the switch is set, its own load otherwise."""
    from torch._inductor.codegen import cpp

    stock_load = cpp.CppVecKernel.load

    def load(self, name: str, index: sympy.Expr):
        if isinstance(config.post_grad_custom_post_pass, HardwareGathers):
            renamed = self.rename_indexing(index)
            try:
                line = _gather_line(self, name, renamed)
            except AttributeError as e:  # only torch 2.13 is tested; another's kernel may lack these fields
                warnings.warn(f"aflc_gym.gathers does not know this torch's Inductor ({e}); its own loads are used",
                              stacklevel=2)
                line = None
            if line is not None:
                csevar = self.cse.generate(self.loads, line, dtype=torch.float32)
                csevar.update_on_args("load", (self, name, renamed), {})
                csevar.is_vec = True
                return csevar
        return stock_load(self, name, index)

    cpp.CppVecKernel.load = load
