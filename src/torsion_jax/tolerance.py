"""Tolerance Monte Carlo: parameter distributions → eigenfrequency distributions, resonance probabilities, and a
variance-based ranking of the tolerances (first-order and total Sobol indices, checked against the linearised
autodiff estimate).

**Tolerance file** (TOML). Sections and keys are the design file's (`section.key`, docs/formats.md §1); each entry is an
inline table. An optional `[settings]` table holds defaults of the study.

```toml
[settings]                 # all optional
samples = 4096             # base sample size N (rounded up to a power of two: Sobol' points)
seed = 0
band_pct = 5.0             # "near an order" means within ±band_pct % of the mode's frequency
rpm = [900.0, 2600.0]      # rotor speed range of the operating range [rpm]

[stiffness]
mesh1 = { distribution = "normal", rel_std = 0.08 }          # mean = design value unless `mean` is given
freewheel = { distribution = "uniform", low = 800.0, high = 1200.0 }
chain = { distribution = "uniform", rel = 0.15 }             # design value × (1 ± 0.15)
[inertia]
rotor = { distribution = "normal", std = 5.0e-6 }
```

Normal distributions are truncated at ±5σ (the variance changes by less than 1e-5 relative); for inertia, radius and
stiffness they must keep mean − 5σ > 0 so that no sample is non-physical.

**Sobol indices** (Saltelli et al., Comput. Phys. Commun. 181, 2010). With two independent sample matrices A, B
(N × P, from a scrambled Sobol' sequence of dimension 2P) and A_B^(i) = A with column i taken from B:

    V = Var[f(A) ∪ f(B)],   S_i = mean(f(B) (f(A_B^(i)) − f(A))) / V,   S_Ti = mean((f(A) − f(A_B^(i)))²) / (2V)

(the Saltelli 2010 first-order and the Jansen total-effect estimators, on outputs centred by their mean), at
N (P + 2) model evaluations; standard
errors by bootstrap over the N rows. **Linearised estimate:** with the gradient ∂f/∂p_i at the mean design
(forward-mode autodiff through the eigen-solution) and the standard deviations σ_i,

    S_i^lin = (∂f/∂p_i σ_i)² / Σ_j (∂f/∂p_j σ_j)²,

exact for a linear f and the first-order term of the Sobol index otherwise; a large difference says the response is
non-linear over the tolerance range.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import special, stats

from .errors import InputError
from .model.drive_unit import get_param, set_params

SCHEMA = "torsion-jax/tolerance/1"
_TRUNC_SIGMA = 5.0
_POSITIVE = ("inertia", "radius", "stiffness")
_ENTRY_KEYS = {"normal": ("distribution", "mean", "std", "rel_std"), "uniform": ("distribution", "low", "high", "rel")}
_SETTINGS = ("samples", "seed", "band_pct", "rpm")


@dataclasses.dataclass(frozen=True)
class Distribution:
    """The distribution of one parameter: `kind` `"normal"` (`mean`, `std`, truncated at ±5σ) or `"uniform"`
    (`low`, `high`) [SI]."""

    name: str
    kind: str
    mean: float = 0.0
    std: float = 0.0
    low: float = 0.0
    high: float = 0.0

    @staticmethod
    def normal(name: str, mean: float, std: float) -> Distribution:
        return Distribution(name, "normal", mean=float(mean), std=float(std))

    @staticmethod
    def uniform(name: str, low: float, high: float) -> Distribution:
        return Distribution(name, "uniform", mean=0.5 * (low + high), low=float(low), high=float(high))

    @property
    def sigma(self) -> float:
        """Standard deviation [SI] (uniform: (high − low)/√12)."""
        if self.kind == "normal":
            return self.std
        return (self.high - self.low) / math.sqrt(12.0)

    def ppf(self, u):
        """Inverse CDF: unit samples u ∈ (0, 1) → parameter values."""
        u = np.asarray(u, dtype=np.float64)
        if self.kind == "uniform":
            return self.low + u * (self.high - self.low)
        lo, hi = special.ndtr(-_TRUNC_SIGMA), special.ndtr(_TRUNC_SIGMA)
        return self.mean + self.std * special.ndtri(lo + u * (hi - lo))

    def to_dict(self) -> dict:
        if self.kind == "normal":
            return {"name": self.name, "distribution": "normal", "mean": self.mean, "std": self.std,
                    "truncated_sigma": _TRUNC_SIGMA}
        return {"name": self.name, "distribution": "uniform", "low": self.low, "high": self.high}


@dataclasses.dataclass(frozen=True)
class ToleranceSpec:
    """A parsed tolerance file: the distributions and the `[settings]` (None where not given)."""

    distributions: tuple[Distribution, ...]
    samples: int | None = None
    seed: int | None = None
    band_pct: float | None = None
    rpm: tuple[float, float] | None = None


def _num(v, where: str, key: str, src) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise InputError(f"{src}: key '{where}.{key}' has value {v!r}; expected a finite number.")
    return float(v)


def parse_tolerances(data: dict, model, source: str | Path = "<tolerances>") -> ToleranceSpec:
    """Validate a parsed tolerance table against `model` (see the module docstring); raises `InputError`. Long by
    nature: one check per key and distribution kind, each with its own one-sentence message."""
    from .sweep import sweepable_names

    src = str(source)
    allowed = set(sweepable_names(model))
    dists: list[Distribution] = []
    settings = data.get("settings", {})
    if not isinstance(settings, dict):
        raise InputError(f"{src}: 'settings' is {settings!r}; expected a table [settings].")
    for k in settings:
        if k not in _SETTINGS:
            raise InputError(f"{src}: unknown key 'settings.{k}'; expected one of: {', '.join(_SETTINGS)}.")
    for sec, table in data.items():
        if sec == "settings":
            continue
        if not isinstance(table, dict):
            raise InputError(f"{src}: '{sec}' is {table!r}; expected a table [{sec}] of parameter tolerances.")
        for key, entry in table.items():
            name = f"{sec}.{key}"
            if name not in allowed:
                raise InputError(f"{src}: '{name}' is not a parameter of the design; expected one of: "
                                 f"{', '.join(sorted(allowed))}.")
            if not isinstance(entry, dict):
                raise InputError(f"{src}: key '{name}' has value {entry!r}; expected an inline table such as "
                                 "{ distribution = \"normal\", rel_std = 0.05 }.")
            kind = entry.get("distribution")
            if kind not in _ENTRY_KEYS:
                raise InputError(f"{src}: key '{name}.distribution' has value {kind!r}; expected \"normal\" or "
                                 "\"uniform\".")
            for k in entry:
                if k not in _ENTRY_KEYS[kind]:
                    raise InputError(f"{src}: unknown key '{name}.{k}' for a {kind} distribution; expected one of: "
                                     f"{', '.join(_ENTRY_KEYS[kind])}.")
            nominal = float(get_param(model, name))
            if kind == "normal":
                mean = _num(entry["mean"], name, "mean", src) if "mean" in entry else nominal
                has = [k for k in ("std", "rel_std") if k in entry]
                if len(has) != 1:
                    raise InputError(f"{src}: '{name}' gives {has or 'neither'} of std, rel_std; expected exactly "
                                     "one.")
                val = _num(entry[has[0]], name, has[0], src)
                if val <= 0:
                    raise InputError(f"{src}: key '{name}.{has[0]}' has value {val!r}; expected a positive number.")
                std = val if has[0] == "std" else val * abs(mean)
                if sec in _POSITIVE and mean - _TRUNC_SIGMA * std <= 0:
                    raise InputError(f"{src}: '{name}' has mean {mean:g} and std {std:g}; expected std < mean/5 so "
                                     "that no sample is non-physical.")
                dists.append(Distribution.normal(name, mean, std))
            else:
                if "rel" in entry:
                    if "low" in entry or "high" in entry:
                        raise InputError(f"{src}: '{name}' gives both rel and low/high; expected one of them.")
                    rel = _num(entry["rel"], name, "rel", src)
                    if not 0 < rel < 1:
                        raise InputError(f"{src}: key '{name}.rel' has value {rel!r}; expected 0 < rel < 1.")
                    lo, hi = nominal * (1 - rel), nominal * (1 + rel)
                else:
                    if "low" not in entry or "high" not in entry:
                        raise InputError(f"{src}: '{name}' is uniform without low and high; expected low and high "
                                         "or rel.")
                    lo, hi = _num(entry["low"], name, "low", src), _num(entry["high"], name, "high", src)
                if not lo < hi:
                    raise InputError(f"{src}: '{name}' has low {lo:g} and high {hi:g}; expected low < high.")
                if (sec in _POSITIVE and lo <= 0) or lo < 0:
                    raise InputError(f"{src}: key '{name}.low' has value {lo:g}; expected a "
                                     f"{'positive' if sec in _POSITIVE else 'non-negative'} value.")
                dists.append(Distribution.uniform(name, lo, hi))
    if not dists:
        raise InputError(f"{src}: no parameter tolerances; expected at least one entry such as "
                         "[stiffness] mesh1 = { distribution = \"normal\", rel_std = 0.05 }.")
    samples = seed = band = rpm = None
    if "samples" in settings:
        samples = settings["samples"]
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 8:
            raise InputError(f"{src}: key 'settings.samples' has value {samples!r}; expected an integer >= 8.")
    if "seed" in settings:
        seed = settings["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"{src}: key 'settings.seed' has value {seed!r}; expected a non-negative integer.")
    if "band_pct" in settings:
        band = _num(settings["band_pct"], "settings", "band_pct", src)
        if not 0 < band < 100:
            raise InputError(f"{src}: key 'settings.band_pct' has value {band!r}; expected 0 < band_pct < 100.")
    if "rpm" in settings:
        r = settings["rpm"]
        if not (isinstance(r, list) and len(r) == 2):
            raise InputError(f"{src}: key 'settings.rpm' has value {r!r}; expected [RPM_LO, RPM_HI].")
        lo, hi = (_num(x, "settings", "rpm", src) for x in r)
        if not 0 < lo <= hi:
            raise InputError(f"{src}: key 'settings.rpm' has value {r!r}; expected 0 < RPM_LO <= RPM_HI.")
        rpm = (lo, hi)
    return ToleranceSpec(tuple(dists), samples, seed, band, rpm)


def load_tolerances(path: str | Path, model) -> ToleranceSpec:
    """Read and validate a tolerance TOML file (module docstring); raises `InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: tolerance file not found; expected a TOML file of parameter distributions.")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc}); expected a tolerance file.") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file; expected a TOML tolerance file.") from None
    return parse_tolerances(data, model, path)


def generic_tolerances(model, stiffness_rel_std: float = 0.05, inertia_rel_std: float = 0.02) -> ToleranceSpec:
    """A generic production-tolerance assumption when no file is given: normal, `stiffness_rel_std` relative on every
    stiffness and `inertia_rel_std` on every inertia. An assumption to be replaced by the unit's real tolerances."""
    from .model.drive_unit import param_names

    d = []
    for n in param_names(model, ("inertia", "stiffness")):
        rel = inertia_rel_std if n.startswith("inertia.") else stiffness_rel_std
        v = float(get_param(model, n))
        d.append(Distribution.normal(n, v, rel * v))
    return ToleranceSpec(tuple(d))


# --- Sobol indices ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SobolResult:
    """First-order `first` and total `total` indices, shape (K, P), bootstrap standard errors, output variance (K,)."""

    first: np.ndarray
    total: np.ndarray
    first_se: np.ndarray
    total_se: np.ndarray
    variance: np.ndarray
    samples: int


def saltelli_matrices(dists: Sequence[Distribution], n: int, seed: int = 0):
    """A, B (n, P) and the P matrices A_B^(i), from a scrambled Sobol' sequence of dimension 2P (n → power of 2)."""
    P = len(dists)
    m = max(3, math.ceil(math.log2(max(n, 8))))
    u = stats.qmc.Sobol(d=2 * P, scramble=True, seed=seed).random_base2(m)
    eps = 0.5 / 2**m  # keep strictly inside (0, 1) for the inverse CDFs
    u = np.clip(u, eps, 1 - eps)
    x = np.stack([d.ppf(u[:, j]) for j, d in enumerate(list(dists) * 2)], axis=1)  # columns P… are B's
    A, B = x[:, :P], x[:, P:]
    ABs = []
    for i in range(P):
        AB = A.copy()
        AB[:, i] = B[:, i]
        ABs.append(AB)
    return A, B, ABs


def sobol_from_evaluations(fA, fB, fABs, n_boot: int = 200, seed: int = 0) -> SobolResult:
    """Saltelli (2010) first-order and Jansen total indices from model outputs fA, fB (n, K) and fAB (P × (n, K))."""
    fA, fB = np.asarray(fA, float), np.asarray(fB, float)
    fAB = np.stack([np.asarray(x, float) for x in fABs])  # (P, n, K)
    # Centre the outputs: the estimators are shift-invariant in expectation, but a large mean (an eigenfrequency of
    # 1 kHz with a 2 Hz spread) inflates the variance of the first-order estimator by (mean/std)².
    c = np.mean(np.concatenate([fA, fB]), axis=0)
    fA, fB, fAB = fA - c, fB - c, fAB - c
    n = fA.shape[0]

    def est(idx):
        a, b, ab = fA[idx], fB[idx], fAB[:, idx]
        V = np.var(np.concatenate([a, b]), axis=0)
        V = np.where(V > 0, V, np.nan)
        S = np.mean(b[None] * (ab - a[None]), axis=1) / V
        ST = 0.5 * np.mean((a[None] - ab) ** 2, axis=1) / V
        return S.T, ST.T, V  # (K, P)

    S, ST, V = est(np.arange(n))
    rng = np.random.default_rng(seed)
    boots = [est(rng.integers(0, n, n)) for _ in range(n_boot)]
    S_se = np.std([b[0] for b in boots], axis=0)
    ST_se = np.std([b[1] for b in boots], axis=0)
    return SobolResult(S, ST, S_se, ST_se, V, n)


def sobol_indices(fun: Callable[[np.ndarray], np.ndarray], dists: Sequence[Distribution], n: int = 4096,
                  seed: int = 0, n_boot: int = 200) -> SobolResult:
    """First-order and total Sobol indices of `fun` ((m, P) → (m, K)) under independent `dists`.

    Costs n (P + 2) evaluations of `fun` (n rounded up to a power of two).
    """
    A, B, ABs = saltelli_matrices(dists, n, seed)
    out = fun(np.concatenate([A, B, *ABs]))
    out = np.asarray(out, float)
    out = out.reshape(out.shape[0], -1)
    N = A.shape[0]
    fA, fB = out[:N], out[N:2 * N]
    fABs = [out[(2 + i) * N:(3 + i) * N] for i in range(len(dists))]
    return sobol_from_evaluations(fA, fB, fABs, n_boot=n_boot, seed=seed)


def linearised_indices(grad: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """S_i^lin = (∂f/∂p_i σ_i)² / Σ_j (∂f/∂p_j σ_j)² for gradients (K, P) and standard deviations (P,)."""
    c = (np.asarray(grad) * np.asarray(sigma)[None, :]) ** 2
    tot = c.sum(axis=1, keepdims=True)
    return c / np.where(tot > 0, tot, np.nan)


def frequency_gradient(model, names: Sequence[str], at: Sequence[float] | None = None) -> np.ndarray:
    """∂f_i/∂p_j [Hz per SI unit] at `at` (default: the model's values) by forward-mode autodiff, shape (m, P)."""
    from .modal import frequencies_hz

    p0 = jnp.asarray([float(get_param(model, n)) for n in names] if at is None else at, dtype=jnp.float64)

    def f(p):
        return frequencies_hz(set_params(model, dict(zip(names, p, strict=True))))

    return np.asarray(jax.jacfwd(f)(p0))


# --- the study --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ToleranceResult:
    """Monte Carlo result. Arrays over the 2N independent samples (A ∪ B) unless noted.

    **Fields:** `names`, `distributions`, `values` (2N, P), `frequencies_hz` (2N, m), `margins_pct` (2N, m),
    `min_margin_pct` (2N,), `band_pct`, `rpm`, `p_near` (m,) probability that mode i lies within ±band of an order
    in the speed range, `p_any`, `sobol` (rows: the m modes, then `min_margin_pct`), `linear` (m, P) linearised
    indices of the frequencies, `gradient` (m, P) [Hz/SI], `nominal_hz` (m,), `ranking` (list of dicts).
    """

    names: list[str]
    distributions: list[Distribution]
    values: np.ndarray
    frequencies_hz: np.ndarray
    margins_pct: np.ndarray
    min_margin_pct: np.ndarray
    band_pct: float
    rpm: tuple[float, float]
    p_near: np.ndarray
    p_any: float
    sobol: SobolResult
    linear: np.ndarray
    gradient: np.ndarray
    nominal_hz: np.ndarray
    ranking: list[dict]
    orders: list

    def summary(self) -> dict:
        """The `torsion-jax/tolerance/1` object (JSON-ready)."""
        f = self.frequencies_hz
        m = f.shape[1]
        modes = []
        for i in range(m):
            modes.append({
                "mode": i + 1, "nominal_hz": float(self.nominal_hz[i]), "mean_hz": float(f[:, i].mean()),
                "std_hz": float(f[:, i].std(ddof=1)),
                "p05_hz": float(np.percentile(f[:, i], 5)), "p50_hz": float(np.percentile(f[:, i], 50)),
                "p95_hz": float(np.percentile(f[:, i], 95)), "p_near_order": float(self.p_near[i]),
                "sobol_first": dict(zip(self.names, self.sobol.first[i].tolist(), strict=True)),
                "sobol_total": dict(zip(self.names, self.sobol.total[i].tolist(), strict=True)),
                "sobol_first_se": dict(zip(self.names, self.sobol.first_se[i].tolist(), strict=True)),
                "linearised": dict(zip(self.names, self.linear[i].tolist(), strict=True)),
            })
        return {
            "schema": SCHEMA, "samples": int(f.shape[0]), "band_pct": self.band_pct, "rpm_range": list(self.rpm),
            "distributions": [d.to_dict() for d in self.distributions], "p_any_mode_near_order": self.p_any,
            "modes": modes,
            "min_margin": {"mean_pct": float(self.min_margin_pct.mean()),
                           "p05_pct": float(np.percentile(self.min_margin_pct, 5)),
                           "sobol_first": dict(zip(self.names, self.sobol.first[m].tolist(), strict=True)),
                           "sobol_total": dict(zip(self.names, self.sobol.total[m].tolist(), strict=True))},
            "ranking": self.ranking,
            "method": "Saltelli 2010 first-order / Jansen total Sobol indices on a scrambled Sobol' design; "
                      "linearised S_i = (df/dp_i sigma_i)^2 / sum_j (df/dp_j sigma_j)^2 at the mean design",
        }


def tolerance_study(model, spec: ToleranceSpec | Sequence[Distribution], *, samples: int | None = None,
                    seed: int | None = None, band_pct: float | None = None, rpm: tuple[float, float] | None = None,
                    chunk: int = 8192, n_boot: int = 200) -> ToleranceResult:
    """Monte Carlo over the tolerances of `spec` (module docstring).

    **Arguments:**
    - `model`: nominal design; `spec`: a `ToleranceSpec` (from `load_tolerances`) or distributions.
    - `samples`: base sample size N (2^k; N (P + 2) designs are evaluated); default the file's or 2048.
    - `seed`, `band_pct` (default 5 %), `rpm` (default the file's, else `sweep.parse_rpm(None, model)`).
    - `chunk`: designs per compiled batch.

    **Returns:** a `ToleranceResult`.
    """
    from .sweep import SweepConfig, evaluate_sharded, get_evaluator, parse_rpm

    if not isinstance(spec, ToleranceSpec):
        spec = ToleranceSpec(tuple(spec))
    dists = list(spec.distributions)
    names = [d.name for d in dists]
    samples = samples or spec.samples or 2048
    seed = seed if seed is not None else (spec.seed if spec.seed is not None else 0)
    band = band_pct if band_pct is not None else (spec.band_pct if spec.band_pct is not None else 5.0)
    rpm = rpm or spec.rpm or parse_rpm(None, model)
    A, B, ABs = saltelli_matrices(dists, samples, seed)
    N, P = A.shape
    ev = get_evaluator(model, SweepConfig(tuple(names), (float(rpm[0]), float(rpm[1])), sensitivities=False,
                                            track=False))
    X = np.concatenate([A, B, *ABs])
    parts = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for s in range(0, X.shape[0], chunk):
            parts.append(evaluate_sharded(ev, X[s:s + chunk], pad_to=min(chunk, X.shape[0])))
    m = ev.n_modes
    freq = np.concatenate([np.stack([p[f"f{i + 1}_hz"] for i in range(m)], axis=1) for p in parts])
    marg = np.concatenate([np.stack([p[f"margin{i + 1}_pct"] for i in range(m)], axis=1) for p in parts])
    mm = np.concatenate([p["min_margin_pct"] for p in parts])
    Y = np.concatenate([freq, mm[:, None]], axis=1)
    sob = sobol_from_evaluations(Y[:N], Y[N:2 * N], [Y[(2 + i) * N:(3 + i) * N] for i in range(P)], n_boot, seed)
    mean = [d.mean for d in dists]
    grad = frequency_gradient(model, names, mean)
    lin = linearised_indices(grad, np.array([d.sigma for d in dists]))
    iid = slice(0, 2 * N)
    p_near = (marg[iid] <= band).mean(axis=0)
    p_any = float((mm[iid] <= band).mean())
    ranking = _ranking(names, sob, lin, freq[iid], p_near)
    return ToleranceResult(
        names=names, distributions=dists, values=X[iid], frequencies_hz=freq[iid], margins_pct=marg[iid],
        min_margin_pct=mm[iid], band_pct=band, rpm=(float(rpm[0]), float(rpm[1])), p_near=p_near, p_any=p_any,
        sobol=sob, linear=lin, gradient=grad, nominal_hz=np.asarray(ev.nominal_hz), ranking=ranking,
        orders=ev.orders,
    )


def _ranking(names, sob: SobolResult, lin, freq, p_near) -> list[dict]:
    """Tolerances ranked by the relative frequency spread they cause: score_j = Σ_i w_i S_Ti,j with
    w_i = CV_i² / Σ_k CV_k², CV_i = std(f_i)/mean(f_i) — the share of the summed *relative* frequency variance
    (each mode counted by its spread in %, not in Hz, so high modes do not dominate), with the mode where the
    tolerance matters most."""
    m = freq.shape[1]
    var = freq.var(axis=0)
    cv2 = var / freq.mean(axis=0) ** 2
    w = cv2 / cv2.sum()
    total = np.nan_to_num(sob.total[:m])
    first = np.nan_to_num(sob.first[:m])
    score = (w[:, None] * total).sum(axis=0)
    order = np.argsort(-score)
    out = []
    for j in order:
        i = int(np.argmax(total[:, j]))
        out.append({"parameter": names[j], "score": float(score[j]), "most_affected_mode": i + 1,
                    "sobol_first": float(first[i, j]), "sobol_total": float(total[i, j]),
                    "linearised": float(np.nan_to_num(lin[i, j])),
                    "std_hz_of_mode": float(np.sqrt(var[i]))})
    return out
