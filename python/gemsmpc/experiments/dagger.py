"""`gemsmpc policy`: learn u_k = π(x_k, reference_k) from exact GEM-SMPC by DAgger.

Rounds r = 0, ..., R−1, each of `rollouts` closed-loop rollouts of `cycles` cycles on the
plant of the models' system (the study's plant):

- round 0 applies the exact controller's own input (its trajectory: behavioural cloning);
  round r ≥ 1 applies the policy fitted after round r − 1 (without its guard), so the data
  holds the states the policy itself visits (DAgger, Ross et al. 2011, β_r = 1[r = 0]);
- every visited state is labelled with the exact controller's *applied* input u0 (the input
  the study would apply). The exact controller shadows the rollout: it solves at every
  visited state, warm-started from its own previous solution at the previous visited state
  of the same rollout (exactly as in the study: cheap, ≈ 5 iterations), cold with the gain
  template at cycle 0 (`reset()` per rollout). Labels whose solve failed (a fallback input)
  are dropped and counted;
- rollout j of a round uses the system's reference schedule (even j) or a randomised step
  profile (odd j: holds uniform in `segment_range` cycles; each tracked state that varies
  over the schedule takes levels uniform in its range, `step_range` or by default the
  schedule's range widened by 5 % of its span on each side; the others keep their
  scheduled value); the start state is the system's study start (`[reference] start`); its
  noise (cycles, noise_dim) is
  `default_rng(SeedSequence([seed, 0x9014, r, j]))`, a stream disjoint from the study's
  (entropy [seed, run]), so the study is a held-out evaluation;
- after each round the policy is refitted from scratch on all labels so far (`fit_policy`).

Work is parallel over processes (`gemsmpc.experiments.runner.map_tasks`: the study's local
pool or Dask) and resumable: each rollout is written, atomically, to
``<out>/rollouts/round_<r>/rollout_<j>.npz`` when it arrives; a rerun of the same command
skips the finished rollouts and refits (deterministically) to the same policy. The directory
is held by one process at a time (`DirectoryLock`); other settings into it are refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gemsmpc.errors import GemsmpcError
from gemsmpc.fileio import DirectoryLock, atomic_write, atomic_write_json
from gemsmpc.limits import check_memory
from gemsmpc.models.networks import F64, MlpSpec
from gemsmpc.policy.file import JSON_NAME, PolicyFile, save_policy

if TYPE_CHECKING:
    from gemsmpc.system import System

SETTINGS_NAME = "policy_settings.json"
ROLLOUTS = "rollouts"
REPORT_NAME = "training.json"


@dataclass(frozen=True)
class PolicySettings:
    """Everything that decides the policy (its digest tags the directory).

    DAgger: `rounds` (round 0 = exact rollouts), `rollouts` per round, `cycles` per rollout,
    `seed`; references: `step_range` (the randomised levels of the varying tracked state,
    its unit; None: the schedule's range widened, module doc), `segment_range` [cycles];
    network: `members` (ensemble size K), `hidden` widths, `activation`; fit: `steps`
    full-batch Adam steps at learning rate `lr` (cosine decay to lr/100), `validation` share
    held out for the guard; guard: `anchors` (stored training states), `guard_quantile`
    (the thresholds are this quantile of the held-out states' distance and disagreement);
    `models_hash`: the models directory; `controller_config`: the exact controller's
    `ControllerConfig` options.
    """

    rounds: int = 4
    rollouts: int = 8
    cycles: int = 120
    seed: int = 0
    step_range: tuple[float, float] | None = None
    segment_range: tuple[int, int] = (15, 45)
    members: int = 4
    hidden: tuple[int, ...] = (32, 32)
    activation: str = "tanh"
    steps: int = 800
    lr: float = 1e-2
    validation: float = 0.1
    anchors: int = 2048
    guard_quantile: float = 0.995
    models_hash: str = ""
    controller_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("rounds", "rollouts", "cycles", "members", "steps", "anchors"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{key}: must be a positive integer, got {v!r}")
        if not (0.0 < self.validation < 1.0):
            raise ValueError(f"validation: must be in (0, 1), got {self.validation}")
        if not (0.5 <= self.guard_quantile <= 1.0):
            raise ValueError(f"guard_quantile: must be in [0.5, 1], got {self.guard_quantile}")
        if self.step_range is not None:
            lo, hi = self.step_range
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"step_range: need finite low < high, got {self.step_range}")
        a, b = self.segment_range
        if not (1 <= a <= b):
            raise ValueError(f"segment_range: need 1 <= low <= high, got {self.segment_range}")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ValueError(f"hidden: positive widths, got {self.hidden}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: must be positive, got {self.lr}")
        if not isinstance(self.controller_config, dict):
            raise ValueError(f"controller_config: a dict of ControllerConfig options, got "
                             f"{type(self.controller_config).__name__}")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["step_range"] = None if self.step_range is None else list(self.step_range)
        d["segment_range"] = list(self.segment_range)
        d["hidden"] = list(self.hidden)
        return d

    def digest(self) -> str:
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


# --- rollouts (worker side) ------------------------------------------------------------------

@dataclass(frozen=True)
class RolloutTask:
    """Rollout `index` of round `round` (picklable); `policy` None applies the exact input."""

    settings: dict[str, Any]
    models_dir: str
    round: int
    index: int
    policy: PolicyFile | None


def step_ranges(s: PolicySettings, system: System) -> dict[int, tuple[float, float]]:
    """tracked column -> (low, high) of the randomised levels, for every tracked state that
    varies over the system's schedule (module doc); ValueError when `step_range` is given
    but not exactly one tracked state varies."""
    values = np.array([v for _c, v in system.reference.schedule], dtype=np.float64)
    varying = [i for i in range(values.shape[1]) if np.ptp(values[:, i]) > 0]
    if s.step_range is not None:
        if len(varying) != 1:
            names = ", ".join(system.reference.tracked)
            raise ValueError(f"step_range: one range for one varying tracked state; system "
                             f"{system.name!r} varies {len(varying)} of ({names})")
        return {varying[0]: (float(s.step_range[0]), float(s.step_range[1]))}
    out = {}
    for i in varying:
        lo, hi = float(values[:, i].min()), float(values[:, i].max())
        pad = 0.05 * (hi - lo)
        out[i] = (lo - pad, hi + pad)
    return out


def rollout_reference(s: PolicySettings, rnd: int, index: int, system: System) -> F64:
    """(cycles, n_tracked) references of rollout `index` of round `rnd` (module doc)."""
    from gemsmpc.experiments.protocol import StudySettings

    base = StudySettings(controllers=("gem",), cycles=s.cycles, system=system).reference()
    if index % 2 == 0:
        return base
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 0x9015, rnd, index]))
    ranges = step_ranges(s, system)
    ref = np.array(base[:1].repeat(s.cycles, axis=0))  # the non-varying states held
    k = 0
    while k < s.cycles:
        n = int(rng.integers(s.segment_range[0], s.segment_range[1] + 1))
        for i, (lo, hi) in ranges.items():
            ref[k:k + n, i] = rng.uniform(lo, hi)
        k += n
    return ref


def rollout_noise(s: PolicySettings, rnd: int, index: int, noise_dim: int) -> F64:
    """(cycles, noise_dim) plant noise of a training rollout (a stream disjoint from the
    study's)."""
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 0x9014, rnd, index]))
    return rng.standard_normal((s.cycles, noise_dim))


def settings_from_json(d: dict[str, Any]) -> PolicySettings:
    """The settings of `PolicySettings.to_json` (lists back to tuples)."""
    rng = d.get("step_range")
    return PolicySettings(**{**d, "step_range": None if rng is None else tuple(rng),
                             "segment_range": tuple(d["segment_range"]),
                             "hidden": tuple(d["hidden"])})


_CACHE: dict[str, Any] = {}
_LOCK = threading.Lock()


def _exact(models_dir: str, config: dict[str, Any]) -> tuple[Any, Any]:
    key = json.dumps([models_dir, config], sort_keys=True)
    if key not in _CACHE:
        from gemsmpc.controllers.config import ControllerConfig
        from gemsmpc.controllers.sample import GEMSMPC
        from gemsmpc.models import load_models
        from gemsmpc.system import load_system

        models = load_models(models_dir)
        system = getattr(models, "system", None) or load_system(None)
        cfg = ControllerConfig.for_system(system).with_(**config) if config else None
        plant = system.make_plant()
        _CACHE[key] = (system, plant, GEMSMPC(models, cfg))
    return _CACHE[key]  # type: ignore[no-any-return]


def compute_rollout(task: RolloutTask) -> dict[str, Any]:
    """Worker side: one rollout, every visited state labelled by the exact controller."""
    from gemsmpc.experiments.start import start_state
    from gemsmpc.plant.interface import plant_failed

    s = settings_from_json(task.settings)
    with _LOCK:
        system, plant, exact = _exact(task.models_dir, s.controller_config)
        ref = rollout_reference(s, task.round, task.index, system)
        w = rollout_noise(s, task.round, task.index, system.noise_dim)
        x, _u = start_state(system, plant, system.reference.start, ref[0])
        core = task.policy.to_core() if task.policy is not None else None
        n, d = s.cycles, system.dims
        n_t = len(d.tracked)
        out = {
            "features": np.empty((n, d.n_x + n_t)), "label": np.full((n, d.n_u), np.nan),
            "applied": np.empty((n, d.n_u)), "solve_time_s": np.empty(n),
            "iterations": np.empty(n), "warm": np.zeros(n), "success": np.zeros(n),
            "failed": np.zeros(n),
        }
        exact.reset()
        ubuf, gbuf = np.empty(d.n_u), np.empty(2)
        for k in range(n):
            f = np.concatenate([x, ref[k]])
            t0 = time.perf_counter()
            sol = exact.solve(x.copy(), ref[k].copy())
            out["solve_time_s"][k] = time.perf_counter() - t0
            out["features"][k] = f
            out["iterations"][k] = sol.iterations
            out["warm"][k] = sol.warm
            out["success"][k] = sol.success and sol.fallback is None
            if sol.success and sol.fallback is None:
                out["label"][k] = sol.u0
            if core is None:
                u = np.clip(sol.u0, system.u_low, system.u_high)
            else:
                core.decide_into(f, ubuf, gbuf)
                u = ubuf.copy()
            out["applied"][k] = u
            x = np.asarray(plant.step(x, u, w[k]), dtype=np.float64)
            out["failed"][k] = plant_failed(system, plant, x)
    return {"round": task.round, "index": task.index, "arrays": out}


# --- fit (driver side) -----------------------------------------------------------------------

def _normalisation(f: F64) -> tuple[F64, F64]:
    mean = f.mean(0)
    std = f.std(0)
    return mean, np.where(std > 1e-9, std, 1.0)


def policy_names(system: Any = None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(features, outputs) names of a policy of `system` (default: the default system):
    every state, then the reference of every tracked
    state, then every input, each with its unit."""
    from gemsmpc.system import load_system

    system = load_system(system)
    feats = [f"{n} [{u}]" for n, u in zip(system.state_names, system.state_units, strict=True)]
    feats += [f"ref_{system.state_names[t]} [{system.state_units[t]}]"
              for t in system.dims.tracked]
    outs = [f"{n} [{u}]" for n, u in zip(system.input_names, system.input_units, strict=True)]
    return tuple(feats), tuple(outs)


def fit_policy(
    features: F64, labels: F64, s: PolicySettings, u_lo: F64, u_hi: F64, rnd: int,
    progress: Any = None, system: Any = None,
) -> tuple[PolicyFile, dict[str, Any]]:
    """Fit the ensemble on (features (n, n_x + n_tracked), labels (n, n_u)) of `system`
    (default: the virtual engine; it names the features and outputs, `policy_names`) and set
    the guard (module doc of `gemsmpc.policy.file`); deterministic given the data, settings
    and round."""
    import torch

    from gemsmpc.models.networks import build_mlp, deterministic_torch

    n = features.shape[0]
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 0x9016, rnd]))
    perm = rng.permutation(n)
    n_val = max(1, int(round(s.validation * n)))
    val, tr = perm[:n_val], perm[n_val:]
    mean, scale = _normalisation(features[tr])
    z = (features - mean) / scale
    span = u_hi - u_lo
    target = np.clip((labels - u_lo) / span, 0.0, 1.0)
    members = []
    losses = []
    sizes = [features.shape[1], *s.hidden, labels.shape[1]]
    zt = torch.from_numpy(z[tr])
    tt = torch.from_numpy(target[tr])
    zv = torch.from_numpy(z[val])
    tv = torch.from_numpy(target[val])
    for m in range(s.members):
        with deterministic_torch(s.seed * 1000 + rnd * 100 + m) as _gen:
            net = build_mlp(sizes, s.activation, "identity")
            opt = torch.optim.Adam(net.parameters(), lr=s.lr)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, s.steps, eta_min=s.lr / 100)
            for _ in range(s.steps):
                opt.zero_grad()
                loss = torch.mean((torch.sigmoid(net(zt)) - tt) ** 2)
                loss.backward()
                opt.step()
                sched.step()
            with torch.no_grad():
                lt = float(torch.mean((torch.sigmoid(net(zt)) - tt) ** 2))
                lv = float(torch.mean((torch.sigmoid(net(zv)) - tv) ** 2))
        members.append(MlpSpec.from_torch(net))
        losses.append({"train_mse": lt, "validation_mse": lv})
        if progress is not None:
            progress.update(1)
    k_anchor = min(s.anchors, tr.size)
    anchors = z[rng.choice(tr, size=k_anchor, replace=False)]
    names, outputs = policy_names(system)
    p = PolicyFile(tuple(members), mean, scale, u_lo, u_hi, anchors, math.inf, math.inf,
                   features=names, outputs=outputs)
    _u, dist, dis = p.to_core().decide_batch(np.ascontiguousarray(features[val]))
    q = s.guard_quantile
    max_distance = float(np.quantile(dist, q))
    max_dis = float(np.quantile(dis, q))
    u_val = _u
    rmse = np.sqrt(np.mean(((u_val - labels[val]) / span) ** 2, axis=0))
    info = {
        "guard": {
            "rule": f"quantile {q} of the held-out states' distance / disagreement",
            "quantile": q,
            "validation_states": int(val.size),
        },
        "fit": {"members": losses, "validation_rmse_over_span": rmse.tolist(),
                "train_states": int(tr.size)},
    }
    return dataclasses.replace(p, max_distance=max_distance, max_disagreement=max_dis,
                               info=info), info


#: Bytes per labelled state (its arrays in the rollout files, the aggregate, the fit's
#: float64 tensors and activations) and per pending rollout task (`policy_memory`).
_BYTES_PER_STATE = 4000
_BYTES_PER_TASK = 200_000


def policy_memory(s: PolicySettings) -> float:
    """Estimated peak memory [bytes] of `train_policy` (the dominant terms)."""
    return (float(_BYTES_PER_STATE) * s.rounds * s.rollouts * s.cycles
            + float(_BYTES_PER_TASK) * s.rollouts)


# --- driver ----------------------------------------------------------------------------------

@dataclass
class PolicyResult:
    out_dir: Path
    policy: PolicyFile
    report: dict[str, Any]
    computed: int
    skipped: int


def _rollout_path(out: Path, rnd: int, j: int) -> Path:
    return out / ROLLOUTS / f"round_{rnd:02d}" / f"rollout_{j:03d}.npz"


def _save_rollout(path: Path, arrays: dict[str, F64]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def _load_rollout(path: Path) -> dict[str, F64]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (ValueError, OSError, EOFError) as exc:
        raise GemsmpcError(f"{path}: unreadable rollout ({exc}); delete it to recompute") from None


def train_policy(
    models_dir: str | Path,
    out_dir: str | Path,
    settings: PolicySettings | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    system: Any = None,
) -> PolicyResult:
    """Run DAgger (module doc) into `out_dir`; write ``policy.json`` + ``policy.npz`` and
    ``training.json`` (labels, exact solves and their times, fit losses, wall times).
    The plant is the models' system; `system` (a System, name or file; None: any), if
    given, must be it (ValueError otherwise, before anything is written)."""
    from gemsmpc.experiments.runner import map_tasks
    from gemsmpc.models import load_models
    from gemsmpc.models.io import models_hash
    from gemsmpc.progress import progress_bar
    from gemsmpc.system import load_system

    wanted = system
    t_start = time.perf_counter()
    s0 = settings or PolicySettings()
    check_memory(policy_memory(s0), f"a policy of {s0.rounds} rounds × {s0.rollouts} rollouts "
                 f"× {s0.cycles} cycles", "reduce --rounds, --rollouts or --cycles")
    models_dir = Path(models_dir).resolve()
    # a clear error for bad models (or a step_range the system cannot take), before anything
    # is written
    system = getattr(load_models(models_dir), "system", None) or load_system(None)
    if wanted is not None and load_system(wanted) != system:
        raise ValueError(f"the models were trained for system {system.name!r}, not "
                         f"{load_system(wanted).name!r} (--system)")
    s = dataclasses.replace(settings or PolicySettings(), models_hash=models_hash(models_dir))
    step_ranges(s, system)
    from gemsmpc.controllers.config import ControllerConfig

    # the exact controller's options, checked against the models' system's configuration
    ControllerConfig.for_system(system).with_(**s.controller_config)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise GemsmpcError(f"--out {out} is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    u_lo, u_hi = system.u_low.copy(), system.u_high.copy()
    with DirectoryLock(out, "policy directory"):
        spath = out / SETTINGS_NAME
        if spath.exists():
            old = json.loads(spath.read_text())
            if old.get("digest") != s.digest():
                diff = sorted(k for k, v in s.to_json().items() if old["settings"].get(k) != v)
                raise GemsmpcError(f"{out} holds a policy of other settings (differing: "
                                   f"{', '.join(diff)}); use another --out")
        else:
            atomic_write_json(spath, {"settings": s.to_json(), "digest": s.digest()})
        policy: PolicyFile | None = None
        feats: list[F64] = []
        labels: list[F64] = []
        stats: list[dict[str, F64]] = []
        computed = skipped = 0
        round_times = []
        bar = progress_bar(total=s.rounds * s.rollouts, desc="policy: DAgger rollouts",
                           unit="rollout", enabled=progress)
        try:
            for rnd in range(s.rounds):
                t_round = time.perf_counter()
                todo = [j for j in range(s.rollouts) if not _rollout_path(out, rnd, j).exists()]
                skipped += s.rollouts - len(todo)
                bar.update(s.rollouts - len(todo))
                tasks = [RolloutTask(s.to_json(), str(models_dir), rnd, j,
                                     None if rnd == 0 else policy) for j in todo]
                for res in map_tasks(compute_rollout, tasks, workers, scheduler):
                    _save_rollout(_rollout_path(out, rnd, res["index"]), res["arrays"])
                    computed += 1
                    bar.update(1)
                t_roll = time.perf_counter() - t_round
                for j in range(s.rollouts):
                    a = _load_rollout(_rollout_path(out, rnd, j))
                    ok = np.all(np.isfinite(a["label"]), axis=1)
                    feats.append(a["features"][ok])
                    labels.append(a["label"][ok])
                    stats.append({**a, "round": np.full(a["features"].shape[0], rnd)})
                t0 = time.perf_counter()
                bar.set_postfix_str(f"round {rnd}: fitting")
                policy, _info = fit_policy(np.concatenate(feats), np.concatenate(labels), s,
                                           u_lo, u_hi, rnd, system=system)
                round_times.append({"round": rnd, "rollouts_s": t_roll,
                                    "fit_s": time.perf_counter() - t0})
        finally:
            bar.close()
        assert policy is not None
        st = {k: np.concatenate([d[k] for d in stats]) for k in stats[0]}
        t_solve = st["solve_time_s"]
        warm = st["warm"] > 0
        report = {
            "settings": s.to_json(),
            "labelled_states": int(sum(f.shape[0] for f in feats)),
            "exact_solves": int(t_solve.size),
            "exact_solves_failed": int(np.sum(st["success"] == 0)),
            "exact_solve_time_s": {
                "total": float(t_solve.sum()),
                "median_warm": float(np.median(t_solve[warm])) if warm.any() else None,
                "median_cold": float(np.median(t_solve[~warm])) if (~warm).any() else None,
                "median_iterations_warm": float(np.median(st["iterations"][warm]))
                if warm.any() else None,
                "cold_solves": int(np.sum(~warm)),
            },
            # the system's failure flag per round
            "failures_in_rollouts": {str(r): int(st["failed"][st["round"] == r].sum())
                                     for r in range(s.rounds)},
            "rounds": round_times,
            "computed_rollouts": computed,
            "skipped_rollouts": skipped,
            "wall_time_s": time.perf_counter() - t_start,
        }
        info = {**policy.info, "models_sha256": s.models_hash,
                "training": {k: v for k, v in report.items() if k != "settings"},
                "settings_digest": s.digest()}
        policy = dataclasses.replace(policy, info=info)
        save_policy(policy, out)
        atomic_write_json(out / REPORT_NAME, report)
    return PolicyResult(out, policy, report, computed, skipped)


__all__ = ["JSON_NAME", "PolicySettings", "PolicyResult", "train_policy", "fit_policy",
           "compute_rollout", "rollout_reference", "rollout_noise", "settings_from_json",
           "step_ranges", "policy_names"]
