"""aflc_gym.codegen: in the compiles that ask for it, hardware gathers (on AVX2 row blocks for 4-column tables) and
loop bodies that allocate only the buffers they use, with the same numbers; other compiles unchanged."""

import random
import re
from functools import partial

import pytest
import torch
from torch._higher_order_ops.scan import scan
from torch._inductor.cpu_vec_isa import VecAVX2, pick_vec_isa
from torch._inductor.utils import run_and_get_code

from aflc_gym import codegen
from aflc_gym.codegen import KERNEL_CODEGEN
from aflc_gym.curves import ActiveForceLengthCurve
from aflc_gym.compiled import KERNEL_OPTIONS


pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not pick_vec_isa(), reason="Inductor makes no vector kernels on this CPU"),
]  # slow: compiles

ROW_BLOCKS = type(pick_vec_isa()) is VecAVX2
TABLE = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
# Constants of the graph, as the curve tables are: three columns (gathered everywhere) and four (row blocks on AVX2).
TABLES = {
    (torch.float32, 3): TABLE[:, :3].contiguous(),
    (torch.float64, 3): TABLE[:, :3].double(),
    (torch.float32, 4): TABLE,
}
CURVE = ActiveForceLengthCurve()


def lookup(x, rows, columns=3):
    """A table lookup per entry (indirect reads) and columns of an (N, 4) buffer (strided reads)."""
    table = TABLES[x.dtype, columns]
    row = (x * 60).floor().int().clamp(0, 63)
    c = torch.index_select(table, 0, row).unbind(-1)
    return c[0] + x * (c[1] + x * c[2]) + (c[3] * x**3 if columns == 4 else 0) + rows[:, 1] * rows[:, 3]


def compiled_code(options, n, dtype=torch.float32, columns=3):
    torch._dynamo.reset()
    gen = torch.Generator().manual_seed(n)
    x, rows = torch.rand(n, generator=gen, dtype=dtype), torch.randn(n, 4, generator=gen, dtype=dtype)
    fn = torch.compile(partial(lookup, columns=columns), options=options)
    torch._dynamo.maybe_mark_dynamic(x, 0)
    torch._dynamo.maybe_mark_dynamic(rows, 0)
    out, code = run_and_get_code(fn, x, rows)
    return out, lookup(x, rows, columns), "\n".join(code)


def assert_four_columns_read_as_one(code):
    """One row block serves a 4-column table's lookup on AVX2; a gather per column elsewhere."""
    assert code.count("_mm256_shuffle_ps(t0, t2, 0x44)") == (1 if ROW_BLOCKS else 0)
    assert code.count("at::vec::gather<4>") == (0 if ROW_BLOCKS else 4)


@pytest.mark.parametrize("n", [1000, 4096])  # 1000: a partial last vector, read the stock way
@pytest.mark.parametrize("cpp_wrapper", [False, True])
def test_the_switch_gathers_in_hardware_with_the_same_numbers(n, cpp_wrapper):
    out, expected, code = compiled_code({"post_grad_custom_post_pass": KERNEL_CODEGEN, "cpp_wrapper": cpp_wrapper}, n)
    # The three table coefficients; the strided columns are read the stock way.
    assert code.count("at::vec::gather<4>") == 3
    assert torch.equal(out, expected)


@pytest.mark.parametrize("n", [1000, 4096])
def test_a_four_column_table_is_read_in_row_blocks_on_avx2(n):
    out, expected, code = compiled_code({"post_grad_custom_post_pass": KERNEL_CODEGEN}, n, columns=4)
    assert_four_columns_read_as_one(code)
    assert torch.equal(out, expected)


def test_compiles_without_the_switch_are_stock():
    out, expected, code = compiled_code({}, 4096)
    assert "at::vec::gather" not in code and "tmpbuf" in code
    assert torch.equal(out, expected)


def test_float64_reads_the_stock_way():
    out, expected, code = compiled_code({"post_grad_custom_post_pass": KERNEL_CODEGEN}, 4096, torch.float64)
    assert "at::vec::gather" not in code
    assert torch.equal(out, expected)


def test_an_inductor_it_does_not_know_gets_its_own_loads(monkeypatch):
    def other_inductor(kernel, name, index):
        raise AttributeError("'CppVecKernel' object has no attribute 'num_elems'")

    monkeypatch.setattr(codegen, "_gather_line", other_inductor)
    with pytest.warns(UserWarning, match="does not know this torch's Inductor"):
        # Compiled afresh: a cached compile would generate no code.
        options = {"post_grad_custom_post_pass": KERNEL_CODEGEN, "fx_graph_cache": False}
        out, expected, code = compiled_code(options, 4096)
    assert "at::vec::gather" not in code
    assert torch.equal(out, expected)


def test_every_compiled_kernel_asks_for_it():
    assert KERNEL_OPTIONS["post_grad_custom_post_pass"] is KERNEL_CODEGEN


def test_a_compiled_curve_lookup_gathers_its_rows_unwrapped():
    x = torch.linspace(0.3, 2.0, 4096)  # both extrapolation rows and the table between
    # Eager first, which resolves the table as muscle_tensors does before any
    # compiled step: compiled first, Dynamo traced its disk cache's lookup.
    expected = CURVE.value_and_slope(x)
    torch._dynamo.reset()
    (value, slope), code = run_and_get_code(torch.compile(CURVE.value_and_slope, options=KERNEL_OPTIONS), x)
    code = "\n".join(code)
    assert_four_columns_read_as_one(code)  # the four coefficient columns
    # Rows are never negative: an index_select's lowering would wrap them anyway, in 64-bit vectors.
    assert "int64_t,2" not in code
    # Eager reads the slope from columns scaled by 1/h ahead of time, compiled code scales it after: rounding apart.
    torch.testing.assert_close(value, expected[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(slope, expected[1], rtol=1e-5, atol=1e-5)


def newton_like(carry, x):
    """A scan body whose intermediates Inductor makes buffers (each read many times), then fuses away."""
    (a,) = carry
    for _ in range(3):
        value, slope = CURVE.value_and_slope(a)
        s = value * slope + x
        a = (a + 0.01 * (s.sin() + s.cos() + s * s + s.exp().clamp_max(2.0) + s.abs())).clamp(0.3, 2.0)
    return [a.clone()], a * 2.0


def unused_allocations(code: str) -> list[str]:
    """Buffers the C++ wrapper allocates and never names again (their handle's declaration and RAII wrapper aside)."""
    names = re.findall(r"aoti_torch_empty_strided\([^;]*&(\w+)_handle\)\);", code)
    return [name for name in names if len(re.findall(rf"\b{name}\b", code)) == 1]


def compiled_loop(options):
    torch._dynamo.reset()
    gen = torch.Generator().manual_seed(0)
    a, xs = 0.5 + torch.rand(1000, generator=gen), torch.rand(5, 1000, generator=gen)
    CURVE.value_and_slope(a)  # its table is built, or read from disk, outside the compile
    fn = torch.compile(
        lambda a, xs: scan(newton_like, [a], xs),
        fullgraph=True,
        options={**options, "cpp_wrapper": True, "fx_graph_cache": False},
    )
    (carry, ys), code = run_and_get_code(fn, a, xs)
    return carry[0], ys, "\n".join(code)


def test_a_loop_body_allocates_only_the_buffers_it_uses():
    carry, ys, code = compiled_loop({"post_grad_custom_post_pass": KERNEL_CODEGEN})
    assert "while (1)" in code and unused_allocations(code) == []
    # Inductor's own code (torch 2.13) allocates fused-away buffers at every step, with the same numbers.
    stock_carry, stock_ys, stock_code = compiled_loop({})
    assert unused_allocations(stock_code)
    assert torch.equal(carry, stock_carry) and torch.equal(ys, stock_ys)


def test_a_scan_is_cached_on_disk_keyed_on_its_body():
    """Inductor bypasses its FX graph cache for a graph with a scan unless told otherwise (torch 2.13):
    KERNEL_OPTIONS tells it, and a changed loop body must miss."""
    from torch._dynamo.utils import counters

    def compiled_scan(k):
        def body(carry, x):
            return [carry[0] * k + x], carry[0] + x

        torch._dynamo.reset()
        fn = torch.compile(
            lambda a, xs: scan(body, [a], xs), fullgraph=True, options={**KERNEL_OPTIONS, "cpp_wrapper": True}
        )
        a, xs = torch.ones(8), torch.ones(3, 8)
        hits = counters["inductor"]["fxgraph_cache_hit"]
        (carry, ys) = fn(a, xs)
        expected = scan(body, [a], xs)
        assert torch.equal(carry[0], expected[0][0]) and torch.equal(ys, expected[1])
        return counters["inductor"]["fxgraph_cache_hit"] - hits

    # A body no earlier run has cached: drawn from the OS, since earlier tests seed torch's and Python's generators.
    k = 1.0 + random.SystemRandom().random()
    assert compiled_scan(k) == 0
    assert compiled_scan(k + 1.0) == 0
    assert compiled_scan(k) == 1
