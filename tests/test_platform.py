"""gemsmpc.platform (the machine beside timings and digests) and GEMSMPC_SIMD (the ceiling
of the Rust core's dispatched kernels)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gemsmpc import _core
from gemsmpc.platform import KERNEL_ENV, describe, isa_level, platform_info

LEVELS = ("portable", "avx2", "avx512")


def test_isa_level_of_flags():
    assert isa_level(set()) == "unknown"
    assert isa_level({"sse2"}) == "sse2"
    assert isa_level({"sse4_2", "popcnt"}) == "sse4.2"
    assert isa_level({"sse4_2", "avx"}) == "avx"
    assert isa_level({"avx", "avx2"}) == "avx"  # AVX2 without FMA is not the avx2 level
    assert isa_level({"avx", "avx2", "fma"}) == "avx2"
    assert isa_level({"avx2", "fma", "avx512f"}) == "avx2"  # no avx512dq
    assert isa_level({"avx2", "fma", "avx512f", "avx512dq"}) == "avx512"


def test_platform_info_describes_this_process(monkeypatch):
    for k in KERNEL_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("OPENBLAS_CORETYPE", "Prescott")  # recorded, as the CI's second pass
    info = platform_info()
    assert json.loads(json.dumps(info)) == info  # JSON-ready
    assert isinstance(info["cpu"], str) and info["cpu"]
    assert info["kernels"]["gemsmpc_core"] == _core.simd_level() in LEVELS
    assert info["kernels"]["env"] == {"OPENBLAS_CORETYPE": "Prescott"}
    assert info["kernels"]["blas"] and all("architecture" in b for b in info["kernels"]["blas"])
    assert info["versions"]["numpy"] == np.__version__
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists() and info["machine"] == "x86_64":
        flags = next(ln for ln in cpuinfo.read_text().splitlines() if ln.startswith("flags"))
        assert info["isa"] == isa_level(set(flags.partition(":")[2].split()))
        assert info["isa"] != "unknown"
    line = describe(info)
    assert info["cpu"] in line and info["isa"] in line and "OPENBLAS_CORETYPE=Prescott" in line
    assert describe(None) == "not recorded"


def _core_level(value: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "GEMSMPC_SIMD": value}
    return subprocess.run(
        [sys.executable, "-c", "from gemsmpc import _core; print(_core.simd_level())"],
        env=env, capture_output=True, text=True, timeout=120,
    )


def test_gemsmpc_simd_caps_the_core_kernels():
    """The ceiling is honoured (never above what the CPU has), and a value not understood
    stops the import with a message naming it."""
    native = _core_level("native")
    assert native.returncode == 0, native.stderr
    best = native.stdout.strip()
    assert best in LEVELS
    for value, want in (("portable", "portable"), ("AVX2", min(best, "avx2", key=LEVELS.index)),
                        ("", best)):
        r = _core_level(value)
        assert r.returncode == 0 and r.stdout.strip() == want, (value, r.stdout, r.stderr)
    bad = _core_level("sse9")
    assert bad.returncode != 0
    assert "GEMSMPC_SIMD=\"sse9\" not understood" in bad.stderr and "portable" in bad.stderr


@pytest.mark.parametrize("level", ["portable", "avx2"])
def test_capped_core_agrees_to_rounding(tmp_path, level):
    """The MLP under another build of the kernels gives the same numbers to rounding (FMA and
    SIMD width move the last bits only): the reason the suite compares such paths within a
    tolerance, never bitwise."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(155, 4))
    lam = rng.normal(size=(155, 2))
    np.save(tmp_path / "x.npy", x)
    np.save(tmp_path / "lam.npy", lam)
    code = (
        "import sys, numpy as np\n"
        "from gemsmpc import _core\n"
        "g = np.random.default_rng(3)\n"
        "sizes = [4, 30, 30, 2]\n"
        "w = [g.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes, sizes[1:])]\n"
        "b = [g.normal(size=o) * 0.1 for o in sizes[1:]]\n"
        "m = _core.Mlp(w, b, ['tanh', 'silu', 'identity'])\n"
        "d, tag = sys.argv[1], sys.argv[2]\n"
        "y, j, h = m.forward_jacobian_hessian(np.load(d + '/x.npy'), np.load(d + '/lam.npy'))\n"
        "np.savez(d + '/' + tag + '.npz', y=y, j=j, h=h)\n"
        "print(_core.simd_level())\n"
    )
    outs, used = {}, {}
    for tag, value in (("native", "native"), ("capped", level)):
        env = {**os.environ, "GEMSMPC_SIMD": value}
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path), tag], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        used[tag] = r.stdout.strip()
        outs[tag] = np.load(tmp_path / f"{tag}.npz")
    assert LEVELS.index(used["capped"]) <= LEVELS.index(level)
    for k in ("y", "j", "h"):
        a, b = outs["native"][k], outs["capped"][k]
        # FMA or not, and the SIMD width, reorder the rounding of sums over <= 30 terms of
        # O(1) products: a few ulps of the largest entry, far below 1e-13 of it
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-13 * np.max(np.abs(a)), err_msg=k)
