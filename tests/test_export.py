"""`gemsmpc export`: the learned policy as C99 (compiled with cc, called through ctypes) and
as ONNX (run by onnxruntime) against the Rust policy, on random states (in and far beyond
the training region: both guard outcomes) and closed-loop states of the plant; the tank's
dimensions and every activation on random-weight policies; bad input (docs/policy.md,
"Deploying without Python")."""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from gemsmpc.cli import main
from gemsmpc.models.networks import MlpSpec
from gemsmpc.policy.export_c import BAD_INPUT, c_double, c_source, write_c
from gemsmpc.policy.export_onnx import onnx_model, write_onnx
from gemsmpc.policy.file import PolicyFile, load_policy
from gemsmpc.system import load_system

CC = shutil.which("cc")
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Werror"]
TANK = Path(__file__).parent / "plants" / "tank.toml"
N_STATES = 10_000
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on this machine")
_D = ctypes.POINTER(ctypes.c_double)


class CPolicy:
    """The exported C file built as a shared library (cc -std=c99 -O2 -Wall -Werror)."""

    def __init__(self, c_path: Path, n_x: int, n_u: int) -> None:
        so = c_path.with_suffix(".so")
        subprocess.run([CC, *CFLAGS, "-fPIC", "-shared", "-o", str(so), str(c_path), "-lm"],
                       check=True, capture_output=True, text=True)
        self.lib = ctypes.CDLL(str(so))
        self.lib.gemsmpc_policy_guard.argtypes = [_D, _D, _D, _D]
        self.lib.gemsmpc_policy.argtypes = [_D, _D, _D]
        self.n_x, self.n_u = n_x, n_u

    def decide(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Features (n, n_in) → u (n, n_u), guard values (n, 2), return codes (n,)."""
        n = f.shape[0]
        x = np.ascontiguousarray(f[:, :self.n_x])
        r = np.ascontiguousarray(f[:, self.n_x:])
        u = np.full((n, self.n_u), -7.0)
        g = np.full((n, 2), -7.0)
        rc = np.empty(n, dtype=int)
        fn = self.lib.gemsmpc_policy_guard
        for i in range(n):
            rc[i] = fn(x[i].ctypes.data_as(_D), r[i].ctypes.data_as(_D),
                       u[i].ctypes.data_as(_D), g[i].ctypes.data_as(_D))
        return u, g, rc


def _onnx_run(path: Path, f: np.ndarray, n_x: int) -> list[np.ndarray]:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {}
    if n_x:
        feeds["x"] = np.ascontiguousarray(f[:, :n_x])
    if f.shape[1] > n_x:
        feeds["ref"] = np.ascontiguousarray(f[:, n_x:])
    return sess.run(["u", "inside", "distance", "disagreement"], feeds)


def _rust(p: PolicyFile, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    u, d, a = p.to_core().decide_batch(np.ascontiguousarray(f))
    return u, d, a, (d <= p.max_distance) & (a <= p.max_disagreement)


def _random_states(p: PolicyFile, system, n: int, seed: int) -> np.ndarray:
    """n features: a third near the anchors (mostly inside), a third in the system's state
    box (and the reference in its tracked states' box), a third far beyond (up to 1e300)."""
    rng = np.random.default_rng(seed)
    k = n // 3
    a = p.anchors[rng.integers(0, p.anchors.shape[0], k)]
    near = p.feat_mean + p.feat_scale * (a + 0.05 * rng.standard_normal(a.shape))
    d = system.dims
    lo = np.concatenate([system.x_low, system.x_low[list(d.tracked)]])
    hi = np.concatenate([system.x_high, system.x_high[list(d.tracked)]])
    box = lo + (hi - lo) * rng.uniform(-0.2, 1.2, (k, lo.size))
    m = n - 2 * k
    far = p.feat_mean + p.feat_scale * rng.standard_normal((m, lo.size)) * 10.0 ** rng.uniform(
        0, 300, (m, 1))
    return np.vstack([near, box, far])


def _closed_loop_states(p: PolicyFile, system, episodes: int, cycles: int) -> np.ndarray:
    """Features of `episodes` closed loops of `cycles` on the system's plant with the Rust
    policy (the safe input when it hands over), DAgger's references and noise."""
    from gemsmpc.experiments.dagger import PolicySettings, rollout_noise, rollout_reference
    from gemsmpc.experiments.start import start_state

    plant = system.make_plant()
    core = p.to_core()
    s = PolicySettings(cycles=cycles, seed=7)
    safe = np.array(system.safe_input, dtype=np.float64)
    u, g = np.empty(p.n_u), np.empty(2)
    out = []
    for e in range(episodes):
        ref = rollout_reference(s, 0, e, system)
        w = rollout_noise(s, 0, e, system.noise_dim)
        x, _ = start_state(system, plant, system.reference.start, ref[0])
        for k in range(cycles):
            f = np.concatenate([x, ref[k]])
            out.append(f)
            inside = core.decide_into(f, u, g)
            x = np.asarray(plant.step(x, u.copy() if inside else safe, w[k]), dtype=np.float64)
    return np.array(out)


@pytest.fixture(scope="module")
def engine_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A policy of the virtual engine trained by DAgger on the tiny test models (~7 s)."""
    from gemsmpc.experiments.dagger import PolicySettings, train_policy
    from gemsmpc.models.io import save_models

    sys.path.insert(0, str(Path(__file__).parent))
    from tinymodels import tiny_models

    d = tmp_path_factory.mktemp("export")
    save_models(tiny_models(), d / "models")
    s = PolicySettings(rounds=1, rollouts=2, cycles=8, members=3, steps=60, anchors=16)
    train_policy(d / "models", d / "pol", s, workers=1, progress=False)
    return d / "pol"


@pytest.fixture(scope="module")
def engine_states(engine_policy: Path) -> dict[str, np.ndarray]:
    p = load_policy(engine_policy)
    system = load_system(None)
    return {"random": _random_states(p, system, N_STATES, 0),
            "closed_loop": _closed_loop_states(p, system, 20, N_STATES // 20)}


@pytest.mark.parametrize("which", ["random", "closed_loop"])
def test_c_and_onnx_agree_with_rust_on_the_engine_policy(
    engine_policy: Path, engine_states: dict[str, np.ndarray], which: str, tmp_path: Path
) -> None:
    p = load_policy(engine_policy)
    f = engine_states[which]
    assert f.shape == (N_STATES, 5) and np.all(np.isfinite(f))
    u, d, a, inside = _rust(p, f)
    if which == "random":
        assert inside.any() and not inside.all()  # both guard outcomes occur
    assert main(["export", "--policy", str(engine_policy), "--format", "c",
                 "--out", str(tmp_path / "pol.c")]) == 0
    assert (tmp_path / "pol.h").is_file()
    cp = CPolicy(tmp_path / "pol.c", 3, 3)
    uc, gc, rc = cp.decide(f)
    assert set(np.unique(rc)) <= {0, 1}  # refuses nothing the Rust policy accepts
    np.testing.assert_allclose(uc, u, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rc == 1, inside)
    np.testing.assert_array_equal(gc[:, 0], d)  # the same sums in the same order
    np.testing.assert_allclose(gc[:, 1], a, rtol=0, atol=1e-12)
    assert main(["export", "--policy", str(engine_policy), "--format", "onnx",
                 "--out", str(tmp_path / "pol.onnx")]) == 0
    onnx.checker.check_model(onnx.load(str(tmp_path / "pol.onnx")), full_check=True)
    uo, io, do, ao = _onnx_run(tmp_path / "pol.onnx", f, 3)
    assert uo.dtype == np.float64 and io.dtype == np.bool_ and io.shape == (N_STATES,)
    assert np.all(np.isfinite(uo))  # every finite state gets a decision, as in Rust
    np.testing.assert_allclose(uo, u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(io, inside)
    np.testing.assert_allclose(do, d, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ao, a, rtol=0, atol=1e-12)


def test_header_names_the_features_and_a_c_caller_compiles(engine_policy: Path,
                                                          tmp_path: Path) -> None:
    """The header: dims, return codes, the feature/output names with units; the docs' C
    caller (docs/policy.md) compiles against it and runs."""
    p = load_policy(engine_policy)
    write_c(p, 3, tmp_path / "policy.c")
    h = (tmp_path / "policy.h").read_text()
    for line in ("#define GEMSMPC_POLICY_NX 3", "#define GEMSMPC_POLICY_NREF 2",
                 "#define GEMSMPC_POLICY_NU 3", "#define GEMSMPC_POLICY_BAD_INPUT (-1)",
                 "int gemsmpc_policy(const double x[], const double ref[], double u[]);"):
        assert line in h
    for name in (*p.features, *p.outputs):
        assert name in h
    caller = tmp_path / "main.c"
    caller.write_text(_doc_caller())
    exe = tmp_path / "main"
    subprocess.run([CC, *CFLAGS, "-o", str(exe), str(caller), str(tmp_path / "policy.c"),
                    "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
    rc, *us = out.split()
    f = np.array([[7.0, 2.8, 3.0, 7.0, 2.8]])
    u, _, _, inside = _rust(p, f)
    assert int(rc) == int(inside[0])
    np.testing.assert_allclose(np.array(us, dtype=float), u[0], rtol=0, atol=1e-12)


def _doc_caller() -> str:
    """The C caller of docs/policy.md (between its ```c fences)."""
    doc = (Path(__file__).parents[1] / "docs" / "policy.md").read_text()
    start = doc.index("```c\n", doc.index("## Deploying without Python")) + 5
    return doc[start:doc.index("```", start)]


def test_non_finite_inputs_are_refused_like_the_rust_policy(engine_policy: Path,
                                                           tmp_path: Path) -> None:
    p = load_policy(engine_policy)
    write_c(p, 3, tmp_path / "pol.c")
    cp = CPolicy(tmp_path / "pol.c", 3, 3)
    good = np.array([7.0, 2.8, 3.0, 7.0, 2.8])
    bad = np.tile(good, (4, 1))
    bad[0, 0], bad[1, 4], bad[2, 2], bad[3, 3] = np.nan, np.inf, -np.inf, np.nan
    for row in bad:
        with pytest.raises(ValueError, match="non-finite|NaN|finite"):
            p.to_core().decide_batch(row[None, :])
    u, g, rc = cp.decide(bad)
    assert np.all(rc == BAD_INPUT) and np.all(u == -7.0) and np.all(g == -7.0)  # untouched
    # the largest finite features are accepted by both (z = ±inf: far outside, handed over)
    huge = np.array([[1.7e308, -1.7e308, 1e308, -1e308, 1.7e308], [0.0] * 5])
    ur, d, _a, inside = _rust(p, huge)
    uc, gc, rc = cp.decide(huge)
    assert list(rc) == [0, 0] and not inside.any()
    np.testing.assert_allclose(uc, ur, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(gc[:, 0], d)
    write_onnx(p, 3, tmp_path / "pol.onnx")
    uo, io, _, _ = _onnx_run(tmp_path / "pol.onnx", np.vstack([bad, huge]), 3)
    # documented: a graph cannot refuse; never inside, NaN in -> NaN out, ±inf clipped
    assert not io.any() and np.all(np.isnan(uo[[0, 3]])) and np.all(np.isfinite(uo[1:3]))
    np.testing.assert_allclose(uo[4:], ur, rtol=0, atol=1e-9)


def _random_policy(n_in: int, n_u: int, hidden: tuple[int, ...], act: str, k: int,
                   seed: int, u_lo: np.ndarray, u_hi: np.ndarray) -> PolicyFile:
    rng = np.random.default_rng(seed)
    sizes = [n_in, *hidden, n_u]
    members = []
    for _ in range(k):
        ws = tuple(rng.standard_normal((o, i)) * 2.0 / np.sqrt(i)
                   for i, o in zip(sizes[:-1], sizes[1:], strict=True))
        bs = tuple(rng.standard_normal(o) for o in sizes[1:])
        members.append(MlpSpec(ws, bs, (act,) * len(hidden) + ("identity",)))
    mean = rng.uniform(-5, 5, n_in)
    scale = rng.uniform(0.1, 3, n_in)
    anchors = rng.standard_normal((37, n_in))
    return PolicyFile(tuple(members), mean, scale, u_lo, u_hi, anchors, 1.0, 0.15,
                      features=tuple(f"f{i} [unit{i}]" for i in range(n_in)),
                      outputs=tuple(f"u{j} [uu{j}]" for j in range(n_u)))


@pytest.mark.parametrize(("hidden", "act", "k"), [
    ((8,), "relu", 1), ((6, 5), "softplus", 2), ((7, 4, 5), "silu", 3), ((), "identity", 2),
    ((9, 9), "tanh", 5),
])
def test_tank_dimensions_and_every_activation(tmp_path: Path, hidden: tuple[int, ...],
                                              act: str, k: int) -> None:
    """Random-weight policies of the tank's dimensions (x: 2 states, ref: 1, u: 1), every
    activation and depth: C and ONNX agree with the Rust policy."""
    tank = load_system(TANK)
    n_x, n_ref, n_u = tank.dims.n_x, len(tank.dims.tracked), tank.dims.n_u
    assert (n_x, n_ref, n_u) == (2, 1, 1)
    p = _random_policy(n_x + n_ref, n_u, hidden, act, k, len(hidden) + k, tank.u_low,
                       tank.u_high)
    f = _random_states(p, tank, 3000, 1)
    _, d, a, _ = _rust(p, f[:1000])  # the near-anchor third: both tests fire on some states
    p = dataclasses.replace(p, max_distance=float(np.median(d)),
                            max_disagreement=np.inf if k == 1 else float(np.median(a)))
    u, d, a, inside = _rust(p, f)
    assert inside.any() and not inside.all()
    src, hdr = c_source(p, n_x, "tank_policy.h")
    (tmp_path / "tank_policy.c").write_text(src)
    (tmp_path / "tank_policy.h").write_text(hdr)
    assert "#define GEMSMPC_POLICY_NX 2" in hdr and "#define GEMSMPC_POLICY_NREF 1" in hdr
    uc, gc, rc = CPolicy(tmp_path / "tank_policy.c", n_x, n_u).decide(f)
    np.testing.assert_allclose(uc, u, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rc == 1, inside)
    np.testing.assert_array_equal(gc[:, 0], d)
    (tmp_path / "tank.onnx").write_bytes(onnx_model(p, n_x).SerializeToString())
    uo, io, _, _ = _onnx_run(tmp_path / "tank.onnx", f, n_x)
    np.testing.assert_allclose(uo, u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(io, inside)


def test_no_reference_features(tmp_path: Path) -> None:
    """n_ref = 0 (every feature is the state): the C function takes ref = NULL, the ONNX
    model has the input x alone."""
    tank = load_system(TANK)
    p = _random_policy(3, 1, (5,), "tanh", 2, 3, tank.u_low, tank.u_high)
    f = _random_states(p, tank, 300, 2)
    u, _, _, inside = _rust(p, f)
    write_c(p, 3, tmp_path / "p.c")
    assert "#define GEMSMPC_POLICY_NREF 0" in (tmp_path / "p.h").read_text()
    cp = CPolicy(tmp_path / "p.c", 3, 1)
    out = np.empty(1)
    for i in range(0, 300, 37):
        x = np.ascontiguousarray(f[i])
        rc = cp.lib.gemsmpc_policy(x.ctypes.data_as(_D), None, out.ctypes.data_as(_D))
        assert rc == int(inside[i]) and abs(out[0] - u[i, 0]) <= 1e-12
    write_onnx(p, 3, tmp_path / "p.onnx")
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["x"]
    uo, io, _, _ = _onnx_run(tmp_path / "p.onnx", f, 3)
    np.testing.assert_allclose(uo, u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(io, inside)


def test_a_policy_of_the_tank_through_the_cli(tmp_path: Path) -> None:
    """`--system` splits the features into x and ref; a mismatch is one line, exit 2."""
    from gemsmpc.policy.file import save_policy

    tank = load_system(TANK)
    p = _random_policy(3, 1, (4,), "tanh", 2, 0, tank.u_low, tank.u_high)
    save_policy(p, tmp_path / "pol")
    assert main(["export", "--policy", str(tmp_path / "pol"), "--system", str(TANK),
                 "--out", str(tmp_path / "t.c")]) == 0
    assert "#define GEMSMPC_POLICY_NX 2" in (tmp_path / "t.h").read_text()
    assert main(["export", "--policy", str(tmp_path / "pol"), "--out",
                 str(tmp_path / "e.c")]) == 2  # the default system: the engine's 5 features
    assert not (tmp_path / "e.c").exists()


def test_literals_read_back_exactly() -> None:
    for v in (0.1, -0.0, 1e-320, 1.7976931348623157e308, 5.0, -3.0, 2.0 ** -1074):
        s = c_double(v)
        assert float(s) == v and np.signbit(float(s)) == np.signbit(v)
        assert any(c in s for c in ".e")
    assert c_double(np.inf) == "HUGE_VAL"
    with pytest.raises(ValueError):
        c_double(np.nan)


def test_bad_input_is_one_line_exit_2(engine_policy: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    cases = [
        (["--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "a.c")],
         "does not exist"),
        (["--policy", str(engine_policy), "--format", "tflite", "--out", str(tmp_path / "a.c")],
         "--format"),
        (["--policy", str(engine_policy), "--out", str(tmp_path / "file" / "a.c")],
         "not a directory"),
        (["--policy", str(engine_policy), "--out", str(tmp_path)], "is a directory"),
        (["--policy", str(engine_policy), "--out", str(tmp_path / "a.h")], "header"),
    ]
    for args, msg in cases:
        capsys.readouterr()
        assert main(["export", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("gemsmpc export: error:") and msg in err
    assert not list(tmp_path.glob("a.*"))
