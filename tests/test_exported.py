"""aflc_gym.exported: a function compiled ahead of time, its disk cache, and what makes it compile again."""

import ast
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

from aflc_gym import exported
from aflc_gym.exported import Exported


# torch 2.13 warns of its own LeafSpec use while packaging; Exported keeps it from its callers.
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("error:.*LeafSpec:FutureWarning")]  # slow: compiles


class State(NamedTuple):
    x: torch.Tensor
    v: torch.Tensor


@dataclass(eq=False)
class Spring:  # compared by identity, as MuscleParams is
    stiffness: float


def advance(spring: Spring, s: State, drive: dict, dt: float):
    """A damped spring's semi-implicit Euler step: the new state, a passed-through tensor, and the spring."""
    v = s.v + dt * (drive["force"] - spring.stiffness * s.x - 0.5 * s.v)
    return State(s.x + dt * v, v), drive["force"], spring


def args(dtype=torch.float32, stiffness=4.0):
    s = State(torch.tensor([1.0, -0.5], dtype=dtype), torch.tensor([0.0, 2.0], dtype=dtype))
    return Spring(stiffness), s, {"force": torch.tensor([0.3, 0.1], dtype=dtype)}, 0.01


def packages(tmp_path):
    return sorted((tmp_path / "aoti").rglob("*.pt2"))


def check(fn, call_args):
    (s, force, spring), (ref_s, ref_force, _) = fn(*call_args), advance(*call_args)
    assert isinstance(s, State) and spring is call_args[0]  # the caller's own objects come back
    for a, b in zip((*s, force), (*ref_s, ref_force)):
        assert a.dtype == b.dtype and a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("AFLC_GYM_CACHE", str(tmp_path))
    return tmp_path


def test_matches_the_function_and_reuses_its_package(cache, monkeypatch, caplog):
    ours = lambda: [r for r in caplog.records if r.name.startswith("aflc_gym")]  # noqa: E731
    step = Exported(advance)
    with caplog.at_level("WARNING", logger="aflc_gym"):
        check(step, args())
    # A compile takes minutes for an env's step: it says so, where, and that it is once.
    # (It may first say that it waits: another test worker compiling the same code holds the lock.)
    [record] = [r for r in ours() if "waiting for another process" not in r.getMessage()]
    assert f"compiling {__name__}.advance ahead of time" in record.getMessage()
    assert str(cache / "aoti") in record.getMessage()
    assert len(packages(cache)) == 1
    # Equal arguments in new objects (a reset's) take the same package, in
    # this process and in a fresh one (a new Exported), without compiling.
    monkeypatch.setattr(
        torch._inductor,
        "aoti_compile_and_package",
        lambda *a, **k: pytest.fail("compiled again instead of loading the package"),
    )
    caplog.clear()
    with caplog.at_level("WARNING", logger="aflc_gym"):
        check(step, args())
        check(Exported(advance), args())
    assert not ours()  # loading says nothing
    assert len(packages(cache)) == 1


def test_equal_arguments_in_other_objects_take_the_fast_path(cache, monkeypatch):
    """Two envs' equal configs, or a reset's new parameters: described once, then matched by identity."""
    step = Exported(advance)
    first, second = args(), args()
    check(step, first)
    check(step, second)  # described, and served by the first's package
    monkeypatch.setattr(exported, "_describe", lambda x: pytest.fail("described again"))
    for call_args in (first, second, first):
        check(step, call_args)
    assert len(step._entries) == 2 and len(packages(cache)) == 1


def test_a_package_that_does_not_load_is_not_kept(cache, monkeypatch):
    """A package that fails to load (CI once made one with an empty metadata file) is not left for later processes."""
    load = torch._inductor.aoti_load_package

    def fails(path):
        raise RuntimeError("parse error: attempting to parse an empty input")

    monkeypatch.setattr(torch._inductor, "aoti_load_package", fails)
    with pytest.raises(RuntimeError, match="empty input"):
        Exported(advance)(*args())
    assert not [p for p in (cache / "aoti").rglob("*") if p.is_file()]
    monkeypatch.setattr(torch._inductor, "aoti_load_package", load)
    check(Exported(advance), args())
    assert len(packages(cache)) == 1


CHILD = """
import logging, sys
sys.path.insert(0, {tests!r})
from test_exported import advance, args
from aflc_gym.exported import Exported
logging.basicConfig(format="%(name)s: %(message)s")
print(Exported(advance)(*args())[0].x.tolist())
"""


def test_processes_compiling_the_same_code_take_turns(cache):
    """Two processes that need the same package at once: one compiles it, the other waits and loads it.
    (Compiling the same code at once, Inductor's shared files could be packaged half-rewritten.)"""
    code = CHILD.format(tests=str(Path(__file__).parent))
    children = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [child.communicate(timeout=600) for child in children]
    assert [child.returncode for child in children] == [0, 0], results
    expected = advance(*args())[0].x.tolist()
    assert [ast.literal_eval(out) for out, _ in results] == [expected, expected]
    log = "".join(err for _, err in results)
    assert log.count("aflc_gym.exported: aflc-gym: compiling") == 1, log
    assert len(packages(cache)) == 1


def test_outputs_a_caller_holds_stay_as_they_were(cache):
    """The next call does not write into the last one's outputs (its kernel's buffers are on the stack)."""
    step = Exported(advance)
    spring, s, drive, dt = args()
    held, force, _ = step(spring, s, drive, dt)
    before = [t.clone() for t in (*held, force)]
    step(spring, held, {"force": drive["force"] * 3.0}, dt)
    for a, b in zip((*held, force), before):
        assert torch.equal(a, b)
    assert force.data_ptr() == drive["force"].data_ptr()  # a passed-through input is not copied


def tally(s: State, count: torch.Tensor):
    """Outputs of three dtypes and several shapes; two of them inputs."""
    return {
        "x": s.x * 2.0,
        "grid": s.v.reshape(1, 2) + 1.0,
        "count": count + 1,
        "moving": s.v != 0,
        "same": s.x,
        "also": count,
    }


def test_an_input_passed_on_is_the_input_not_a_kernel_output(cache):
    step = Exported(tally)
    s, count = args()[1], torch.tensor([3, 4])
    out, ref = step(s, count), tally(s, count)
    assert out.keys() == ref.keys()
    for key in ref:
        assert out[key].dtype == ref[key].dtype and out[key].shape == ref[key].shape
        torch.testing.assert_close(out[key], ref[key])
    assert out["same"] is s.x and out["also"] is count
    (entry,) = step._entries
    assert len(entry.run(entry.take((s, count)))) == 4  # x, grid, count, moving


def test_only_its_own_compiles_take_the_stack_wrapper():
    """A batch's torch.compile later in the process keeps torch's own C++ wrapper."""
    from torch._inductor.codegen import common
    from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

    common.init_backend_registration()
    before = common.device_codegens["cpu"]
    with exported._stack_buffers():
        assert common.device_codegens["cpu"].cpp_wrapper_codegen is CppWrapperCpuArrayRef
    assert common.device_codegens["cpu"] is before


def test_a_remembered_call_is_not_walked(cache, monkeypatch):
    """Generated code takes the tensors out of arguments of a remembered structure; others are walked."""
    step = Exported(advance)
    spring, s, drive, dt = args()
    check(step, (spring, s, drive, dt))
    monkeypatch.setattr(exported, "_split", lambda *a: pytest.fail("walked the arguments"))
    check(step, (spring, State(s.x + 1.0, s.v), {"force": drive["force"] * 2.0}, dt))  # new tensors, same layout
    with pytest.raises(pytest.fail.Exception, match="walked"):
        step(spring, s, {"force": drive["force"], "gain": drive["force"]}, dt)  # another structure
    with pytest.raises(pytest.fail.Exception, match="walked"):
        step(spring, (s.x, s.v), drive, dt)  # another container
    assert len(packages(cache)) == 1


def test_what_shapes_the_code_compiles_anew(cache, monkeypatch):
    step = Exported(advance)
    check(step, args())
    check(step, args(stiffness=9.0))  # a constant of the code
    check(step, args(torch.float64))  # a layout
    s = args()[1]
    check(step, (Spring(4.0), State(s.x[:1], s.v[:1]), {"force": torch.tensor([0.3])}, 0.01))  # a shape
    check(step, (*args()[:3], 0.02))  # a number
    assert len(packages(cache)) == 5
    # One not loaded for KEEP_DAYS days is removed at the next compile.
    old = packages(cache)[0]
    stale = time.time() - (exported.KEEP_DAYS + 1) * 86400
    os.utime(old, (stale, stale))
    # A new torch or CPU is another key.
    monkeypatch.setattr(exported, "_environment", lambda: "another torch")
    check(Exported(advance), args())
    assert len(packages(cache)) == 5 and old not in packages(cache) and not old.with_suffix(".json").exists()


def test_a_keys_last_loaded_packages_are_kept_and_the_others_removed(tmp_path):
    """Of one key's packages (each of other traced source) the VARIANTS last loaded stay; in the root,
    where packages were kept before key folders, only age removes one."""
    root, now = tmp_path / "aoti", time.time()
    key = root / "k"
    key.mkdir(parents=True)
    for k in range(exported.VARIANTS + 2):
        for suffix in (".pt2", ".json"):
            (key / f"v{k}{suffix}").write_text("")
        os.utime(key / f"v{k}.pt2", (now - k, now - k))  # v0 loaded last
    # Other processes' packages being written (written_beside's temporary names), one
    # begun before every package was loaded, and a crash's leftover.
    for name, age in ((".writing", 0), (".begun", 10), (".left", 86400 * (exported.KEEP_DAYS + 1))):
        (key / f"{name}.pt2").write_text("")
        os.utime(key / f"{name}.pt2", (now - age, now - age))
    for name, age in (("flat", 0), ("stale", exported.KEEP_DAYS + 1)):
        (root / f"{name}.pt2").write_text("")
        os.utime(root / f"{name}.pt2", (now - age * 86400, now - age * 86400))
    exported._prune(root)
    assert sorted(p.name for p in key.iterdir()) == sorted(
        [f"v{k}{suffix}" for k in range(exported.VARIANTS) for suffix in (".pt2", ".json")]
        + [".writing.pt2", ".begun.pt2"]
    )
    assert [p.name for p in root.glob("*.pt2")] == ["flat.pt2"]


TRACED = """
import torch
import unused  # noqa: F401 - imported, not run by the export
from helper import scale

def step(x: torch.Tensor):
    return scale(x) + 1.0
"""


def _count_compiles(monkeypatch) -> list:
    compiles: list = []
    compile_ = torch._inductor.aoti_compile_and_package
    monkeypatch.setattr(
        torch._inductor, "aoti_compile_and_package", lambda *a, **k: compiles.append(1) or compile_(*a, **k)
    )
    return compiles


def test_an_edit_of_the_traced_source_compiles_anew_and_its_revert_loads_the_first(cache, monkeypatch):
    """The package's manifest lists the source files its export ran: one of those changed, another
    package is compiled beside the first, which the change reverted loads again; another file changed
    (one the export did not run), it is loaded."""
    code = cache / "code"
    code.mkdir()
    (code / "traced.py").write_text(TRACED)
    (code / "helper.py").write_text("def scale(x):\n    return 2.0 * x\n")
    (code / "unused.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(code))
    import traced

    x = torch.tensor([1.0, 2.0])
    assert Exported(traced.step)(x).tolist() == [3.0, 5.0]
    [package] = packages(cache)
    listed = json.loads(package.with_suffix(".json").read_text())["traced"]
    # This package's files by their names in it, other code's by its path.
    assert {str(code / "traced.py"), str(code / "helper.py"), "aflc_gym:exported.py"} <= set(listed)
    assert not any(
        name.startswith(str(Path(torch.__file__).parent)) or name == str(code / "unused.py") for name in listed
    )
    compiles = _count_compiles(monkeypatch)
    (code / "unused.py").write_text("X = 2\n")
    Exported(traced.step)(x)
    assert not compiles
    (code / "helper.py").write_text("def scale(x):\n    return 2.0 * x  # edited\n")
    Exported(traced.step)(x)
    assert compiles == [1] and len(packages(cache)) == 2 and package in packages(cache)
    (code / "helper.py").write_text("def scale(x):\n    return 2.0 * x\n")
    Exported(traced.step)(x)
    assert compiles == [1]


def test_a_copy_of_this_package_loads_its_packages_and_an_edited_copy_compiles_its_own(cache, monkeypatch):
    """This package in two folders (two clones, a wheel and an editable checkout): the same source loads
    the package the other compiled; edited, it compiles its own, and the first still loads its own."""
    x = torch.tensor([1.0, 2.0])
    copies = [cache / "clone0" / "aflc_gym", cache / "clone1" / "aflc_gym"]
    for copy in copies:
        copy.mkdir(parents=True)
        (copy / "traced.py").write_text(TRACED)
        (copy / "helper.py").write_text("def scale(x):\n    return 2.0 * x\n")
        (copy / "unused.py").write_text("X = 1\n")

    def run(copy):
        monkeypatch.setattr(exported, "_PACKAGE", str(copy))  # the folder this package is read from
        for name in ("traced", "helper", "unused"):
            monkeypatch.delitem(sys.modules, name, raising=False)
        monkeypatch.syspath_prepend(str(copy))
        import traced

        return Exported(traced.step)(x).tolist()

    compiles = _count_compiles(monkeypatch)
    assert run(copies[0]) == [3.0, 5.0] and compiles == [1]
    assert run(copies[1]) == [3.0, 5.0] and compiles == [1]
    (copies[1] / "helper.py").write_text("def scale(x):\n    return 3.0 * x\n")
    assert run(copies[1]) == [4.0, 7.0] and compiles == [1, 1]
    assert run(copies[0]) == [3.0, 5.0] and compiles == [1, 1] and len(packages(cache)) == 2


def test_another_checkouts_package_of_the_same_names_is_not_loaded(cache, monkeypatch):
    """Two folders with a script of the same name and function, outside this
    package: each compiles its own package, though the other's manifest lists
    files that have not changed."""
    results = []
    for k, factor in enumerate((2.0, 3.0)):
        code = cache / f"checkout{k}"
        code.mkdir()
        (code / "traced.py").write_text(TRACED)
        (code / "helper.py").write_text(f"def scale(x):\n    return {factor} * x\n")
        (code / "unused.py").write_text("X = 1\n")
        for name in ("traced", "helper", "unused"):
            monkeypatch.delitem(sys.modules, name, raising=False)
        monkeypatch.syspath_prepend(str(code))
        import traced

        results.append(Exported(traced.step)(torch.tensor([1.0, 2.0])).tolist())
    assert results == [[3.0, 5.0], [4.0, 7.0]] and len(packages(cache)) == 2


def test_refuses_gradients(cache):
    spring, s, drive, dt = args()
    with pytest.raises(ValueError, match="does not differentiate"):
        Exported(advance)(spring, State(s.x.requires_grad_(), s.v), drive, dt)
    assert not packages(cache)
