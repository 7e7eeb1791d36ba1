"""The ctypes mirrors of the C kernel's structs are checked against the compiled kernel at load."""

import ctypes
import warnings

import pytest

from envs import Crawler
from torchsga.experiment import Config, Runner
from torchsga.fast import FusedSGACrawler, NotApplicable, _build, engine
from torchsga.fast.engine import StructLayoutError, check_struct_layout
from torchsga.learners import SGALearner

SUFFIXES = ("_f32", "_f64")


@pytest.fixture(scope="module")
def lib():
    lib = _build.load()
    if lib is None:
        pytest.skip(f"no fused kernel here: {_build.load_error}")
    return lib


def _struct(name, fields):
    return type(name, (ctypes.Structure,), {"_fields_": fields})


def _kernel_layout(lib, suffix, c_name):
    """What the kernel exports for ``c_name``: (sizeof, [(name, offset, size)])."""
    fn = getattr(lib, f"torchsga_struct_layout{suffix}")
    I = ctypes.c_int64  # noqa: E741
    size, names, offsets, sizes = I(), (ctypes.c_char_p * 64)(), (I * 64)(), (I * 64)()
    n = fn(c_name.encode(), ctypes.byref(size), names, offsets, sizes, I(64))
    return size.value, [(names[j].decode(), offsets[j], sizes[j]) for j in range(n)]


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_the_real_mirrors_match_both_kernel_variants(lib, suffix):
    for c_name, mirror in (("Params", engine._Params), ("Common", engine._Common)):
        check_struct_layout(lib, suffix, c_name, mirror)  # raises on any difference
        size, fields = _kernel_layout(lib, suffix, c_name)
        # the export is the C struct: every ctypes field, in order, and nothing else
        assert [f[0] for f in fields] == [f[0] for f in mirror._fields_]
        assert size == ctypes.sizeof(mirror) and size == sum(f[2] for f in fields)
    assert _kernel_layout(lib, suffix, "Params")[1][-1] == ("hist", 20 * 8, 8)


def _params_fields():
    return list(engine._Params._fields_)


WRONG = {
    "two fields swapped": (
        lambda f: [f[1], f[0], *f[2:]], r"field joint_x is at offset 0 \(8 bytes\) in C but at offset 8 \(8 bytes\)"),
    "a field removed": (
        lambda f: [x for x in f if x[0] != "temp_offset"], r"field temp_offset \(C offset 144\) is missing from the ctypes"),
    "a field renamed": (
        lambda f: [("theta1_lo" if n == "lo1" else n, t) for n, t in f], r"field lo1 \(C offset 32\) is missing"),
    "a narrower last field": (
        lambda f: [(n, ctypes.c_int32 if n == "hist" else t) for n, t in f],
        r"field hist is at offset 160 \(8 bytes\) in C but at offset 160 \(4 bytes\)"),
    "an extra field": (lambda f: [*f, ("extra", ctypes.c_double)], r"ctypes has fields the C struct lacks: extra"),
}


@pytest.mark.parametrize("case", list(WRONG))
@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_wrong_mirror_is_caught_with_struct_field_and_offsets(lib, suffix, case):
    edit, message = WRONG[case]
    bad = _struct("_BadParams", edit(_params_fields()))
    with pytest.raises(StructLayoutError, match=rf"^struct Params \(sga_crawler.c, {suffix[1:]} kernel\) vs ctypes "
                                                rf"_BadParams: {message}"):
        check_struct_layout(lib, suffix, "Params", bad)


def test_a_wrong_common_struct_and_an_unknown_name_are_caught(lib):
    f = list(engine._Common._fields_)
    bad = _struct("_BadCommon", [*f[:7], f[8], f[7], *f[9:]])  # curve_count and bin_size swapped
    with pytest.raises(StructLayoutError, match=r"struct Common .* field curve_count is at offset 56 .* offset 64"):
        check_struct_layout(lib, "_f64", "Common", bad)
    with pytest.raises(StructLayoutError, match=r"exports no layout of a struct Pose"):
        check_struct_layout(lib, "_f64", "Pose", engine._Params)


def test_a_mismatch_stops_the_engine_and_the_runner_falls_back_with_the_reason(lib, monkeypatch):
    bad = _struct("_Params", [f for f in _params_fields() if f[0] != "hist"])
    monkeypatch.setattr(engine, "_Params", bad)
    monkeypatch.setattr(engine, "_LAYOUTS_CHECKED", set())
    env = Crawler(4, observation=2, seed=0)
    env.reset()
    with pytest.raises(NotApplicable, match=r"struct Params .* field hist \(C offset 160\) is missing"):
        FusedSGACrawler(env, SGALearner.bernoulli(4, 4, seed=0))
    with pytest.warns(UserWarning, match=r"fast path not used: struct Params .* field hist .* missing"):
        runner = Runner(Config.from_flat(trials=3, steps=100, fast=True, summary_window=100))
    assert runner.path == "general" and runner.engine is None
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the real structs: no warning, the fused path
        assert Runner(Config.from_flat(trials=3, steps=100, fast=True, summary_window=100)).path == "fused"
