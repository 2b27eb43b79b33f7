"""Two changes to the C++ that Inductor generates, for aflc-gym's compiles only.

**Hardware gathers.** Every curve lookup of the core reads four table
coefficients at a row that differs per muscle. Inductor's CPU backend (torch
2.13) emulates such a vector load lane by lane: it stores the index vector to
an array, makes one scalar load per lane into another and loads that as a
vector (16 scalar loads per coefficient for AVX-512). ATen's
``at::vec::gather`` is the ``vgatherdps`` instruction on AVX2 and AVX-512
(and the same lane loop elsewhere). The results are bit-identical.

On AVX2 a curve table's four coefficient columns are one 16-byte row per
muscle, so the four gathers of a lookup become one row block
(:data:`_ROW_BLOCK_AVX2`): a 128-bit load of each of the 8 lanes' rows and
a 4 x 8 transpose, 20 instructions in place of four ``vgatherdps``, which
led a large batch's step under ``perf``; the outputs are the same to the bit.

**A loop body allocates only the buffers it uses.** The C++ wrapper
(``cpp_wrapper``, which aflc-gym's CPU compiles use) inlines the body of a
``scan`` into its loop, and plans the body's allocations with the rest of the
graph's, where only the outer graph's removed buffers are dropped: every
intermediate that fusion removed from the body was still allocated, and freed,
at every step (most of the allocations of a physics step of the env's
control step). The body's removed buffers are now the outer graph's too. Its
kernels, and so its numbers, are the same.

The switch is :data:`KERNEL_CODEGEN`, an Inductor custom post-grad pass that
changes no graph: set as ``post_grad_custom_post_pass`` in a compile's options
(:data:`aflc_gym.compiled.KERNEL_OPTIONS`), it turns both changes on for that
compile and, through its ``uuid``, keys Inductor's cache on this file. Other
compiles in the process get Inductor's code unchanged. The first compile that
runs the pass installs the changes into Inductor's C++ backend, so that
importing aflc-gym does not import that backend (0.3-0.7 s).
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

__all__ = ["KERNEL_CODEGEN", "KernelCodegen"]


@dataclass(frozen=True)
class KernelCodegen(CustomGraphPass):
    """The compile's switch and cache key (see the module docstring)."""

    def __call__(self, graph: torch.fx.graph.Graph) -> None:
        # The graph is unchanged: only the C++ it becomes. Inductor runs its
        # post-grad passes before it generates code.
        _install()

    def uuid(self) -> str:
        return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()


KERNEL_CODEGEN = KernelCodegen()

_INT32_MAX = 2**31 - 1

#: The four coefficient columns of 8 lanes' rows ``r`` of a (rows, 4)
#: float32 table at ``p``, as four vectors: each lane's row is one 128-bit
#: load, rows k and k + 4 share a 256-bit register, and two rounds of
#: unpacks and shuffles transpose the 4 x 8 block.
_ROW_BLOCK_AVX2 = (
    "[](const float* p, at::vec::Vectorized<int32_t> r) {"
    " alignas(32) int32_t i[8]; r.store(i);"
    " auto rows = [&](int k) { return _mm256_insertf128_ps(_mm256_castps128_ps256("
    "_mm_loadu_ps(p + 4 * static_cast<int64_t>(i[k]))), _mm_loadu_ps(p + 4 * static_cast<int64_t>(i[k + 4])), 1); };"
    " __m256 a0 = rows(0), a1 = rows(1), a2 = rows(2), a3 = rows(3);"
    " __m256 t0 = _mm256_unpacklo_ps(a0, a1), t1 = _mm256_unpackhi_ps(a0, a1);"
    " __m256 t2 = _mm256_unpacklo_ps(a2, a3), t3 = _mm256_unpackhi_ps(a2, a3);"
    " return std::array<at::vec::Vectorized<float>, 4>{"
    "_mm256_shuffle_ps(t0, t2, 0x44), _mm256_shuffle_ps(t0, t2, 0xEE),"
    " _mm256_shuffle_ps(t1, t3, 0x44), _mm256_shuffle_ps(t1, t3, 0xEE)}; }"
)


def _gather_line(kernel, name: str, index: sympy.Expr) -> str | None:
    """C++ for a hardware gather of float32 buffer ``name`` at ``index`` (the
    kernel's renamed index), or on AVX2 a column of a row block, or None
    where neither serves: another dtype, a masked or partial vector, or
    offsets that might not fit int32."""
    from torch._inductor.codegen.cpp_utils import cexpr_index
    from torch._inductor.cpu_vec_isa import VecAVX2
    from torch._inductor.virtualized import V

    if V.graph.get_dtype(name) != torch.float32 or kernel._load_mask is not None:
        return None
    if kernel.num_elems != kernel.tiling_factor:
        return None  # the loop's tail: rare, and its lanes past the end must not be read
    lane = kernel.itervars[kernel.tiling_idx]
    indirect = [s for s in index.free_symbols if symbol_is_type(s, SymT.TMP)]
    numel = V.graph.get_numel(name)
    if (
        len(indirect) != 1
        or lane in index.free_symbols
        or not (isinstance(numel, (int, sympy.Integer)) and int(numel) <= _INT32_MAX)
    ):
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
    if (
        type(kernel.vec_isa) is VecAVX2
        and kernel.tiling_factor == 8
        and scale == 4
        and offset.is_Integer
        and 0 <= int(offset) < 4
        and int(numel) % 4 == 0
    ):
        # Inductor's CSE makes the block once per kernel, rows and table: the other three columns reuse it.
        block = kernel.cse.generate(kernel.loads, f"{_ROW_BLOCK_AVX2}({var}, {rows})", dtype=torch.float32)
        return f"{block}[{int(offset)}]"
    return f"at::vec::gather<4>({var} + {cexpr_index(offset)}, {rows} * at::vec::Vectorized<int32_t>({int(scale)}))"


def _switched_on() -> bool:
    return isinstance(config.post_grad_custom_post_pass, KernelCodegen)


@functools.cache
def _install() -> None:
    """Wrap Inductor's vector-kernel load and the C++ wrapper's inlined
    subgraphs: the changes while the switch is set, Inductor's own code
    otherwise."""
    from torch._inductor.codegen import cpp
    from torch._inductor.codegen.cpp_wrapper_cpu import CppWrapperCpu
    from torch._inductor.virtualized import V

    stock_load = cpp.CppVecKernel.load

    def load(self, name: str, index: sympy.Expr):
        if _switched_on():
            renamed = self.rename_indexing(index)
            try:
                line = _gather_line(self, name, renamed)
            except AttributeError as e:  # only torch 2.13 is tested; another's kernel may lack these fields
                warnings.warn(
                    f"aflc_gym.codegen does not know this torch's Inductor ({e}); its own loads are used", stacklevel=2
                )
                line = None
            if line is not None:
                csevar = self.cse.generate(self.loads, line, dtype=torch.float32)
                csevar.update_on_args("load", (self, name, renamed), {})
                csevar.is_vec = True
                return csevar
        return stock_load(self, name, index)

    stock_subgraph = CppWrapperCpu.codegen_subgraph

    def codegen_subgraph(self, subgraph, outer_inputs, outer_outputs):
        stock_subgraph(self, subgraph, outer_inputs, outer_outputs)
        if _switched_on():
            # The inlined body's allocations are planned as the outer
            # graph's (V.graph here); a nested body's reach the top in turn.
            V.graph.removed_buffers |= subgraph.graph.removed_buffers

    cpp.CppVecKernel.load = load  # type: ignore[method-assign]  # the patch this module is
    CppWrapperCpu.codegen_subgraph = codegen_subgraph  # type: ignore[method-assign]
