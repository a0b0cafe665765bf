"""The options of the spectral problem and of the fit on it (`FitOptions`), and the package's optimiser defaults."""

from __future__ import annotations

from dataclasses import dataclass

# The first-order optimiser of both strategies: optax's `adam` after `clip_by_global_norm`. The two learning rates
# are the values each strategy was developed and tested with; they are kept apart on purpose (changing either changes
# the numbers of its reports).
ADAM_CLIP_NORM = 1.0  # the global-norm clip of the gradient before adam (fit and diagnosis)
# the fit's adam phase (`FitOptions.adam_lr`): set with the first fit (issue 4, commit 43a36a6) on the synthetic unit
# of tests/test_fit.py and the RDU-1 campaign of studies/bench_fit.py; its 40 steps only bring the starts into a basin
ADAM_LR_FIT = 0.02
# the diagnosis's masked fits (`diagnosis.likelihood.fit`, 100 or 50 steps from a candidate's start grid): set, down
# from 0.05, with its likelihood-ratio test and the hidden-effect tests of tests/test_diagnose.py (commit dc3bd2f)
ADAM_LR_DIAGNOSIS = 0.03


@dataclass(frozen=True)
class FitOptions:
    """Options of the spectral problem (`prepare_runs`, `fit_measurement_chain`, `misfit_db`) and of `fit` (defaults
    are generic choices, stated; none is tuned to a data set).

    **Arguments:**
    - `loss`: `"log"` (mean squared log-PSD residual) or `"whittle"`.
    - `bands`: frequency bands [(lo, hi), …] [Hz]; default one band from 2 bins up to 0.45 fs (with the measurement
      chain: the sensor floor and the noise edge are seen beyond the noise bandwidth), else up to min(noise
      bandwidth, 0.45 fs).
    - `measurement_chain`: fit the nuisance parameters of the measurement with the unit (a white sensor floor per run
      and channel, the motor-noise level and the shape of its upper edge; `measurement_chain` module). On by default:
      without it a sensor floor is explained by the unit's parameters.
    - `floor_db`: numerical floor P_f of the log loss, dB below the channel's median PSD over the band (default 40
      without the measurement chain); with the measurement chain P_f sits 20 dB below each channel's estimated sensor
      floor (a bias below 0.05 dB) and `floor_db` is not used.
    - `nperseg`: Welch segment length; default the largest power of two ≤ n/4 (≥ 7 averages at 50 % overlap).
    - `include_tones`: model the known order lines.
    - `prior_tolerance`: relative 1-σ tolerance of a prior toward the initial values (None: no prior).
    - `n_starts`: initial guesses of the adam phase; `start_spread`: their log-normal spread [-].
    - `adam_steps`, `adam_lr`, `clip_norm`: the first-order phase (`ADAM_LR_FIT`, `ADAM_CLIP_NORM`); `peak_weight`,
      `wasserstein_weight`: its extra terms (annealed to zero over the phase).
    - `lbfgs_steps`, `ftol`, `gtol`: L-BFGS phase and its convergence criteria: the loss changes by less than `ftol`
      nats of log-likelihood (n_eff/(2ψ₁(K)) per unit of the mean squared log residual) over 3 consecutive steps —
      0.01 nats is far below anything the data can tell apart (a parameter's 1-σ step is 0.5 nats) — or the
      gradient's infinity norm falls below `gtol`.
    - `rel_se_max`, `corr_max`: identifiability thresholds.
    - `peak_prominence_db`: prominence of a picked peak.
    - `progress`: tqdm progress bar on stderr; `seed`: seed of the start perturbations.
    """

    loss: str = "log"
    bands: tuple[tuple[float, float], ...] | None = None
    measurement_chain: bool = True
    floor_db: float = 40.0
    nperseg: int | None = None
    include_tones: bool = True
    prior_tolerance: float | None = None
    n_starts: int = 4
    start_spread: float = 0.1
    adam_steps: int = 40
    adam_lr: float = ADAM_LR_FIT
    clip_norm: float = ADAM_CLIP_NORM
    peak_weight: float = 1.0
    wasserstein_weight: float = 0.0
    lbfgs_steps: int = 150
    ftol: float = 0.01
    gtol: float = 1e-6
    rel_se_max: float = 0.2
    corr_max: float = 0.95
    peak_prominence_db: float = 6.0
    progress: bool = True
    seed: int = 0
