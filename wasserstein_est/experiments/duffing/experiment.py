r"""The paper's Section IV experiment: one trial of every filter on the Duffing oscillator.

A trial draws the true initial state from :math:`\mathcal N(x_0, I)`,
propagates it without process noise, and measures it every ``dt`` seconds
with :math:`y = Cx + v`, :math:`v \sim \mathcal N(0, \sigma^2 I)`.  Every
filter starts from the same prior :math:`\mathcal N(x_0, I)`, sees the same
measurements, and keeps its own particles.  Per step and filter the trial
records the error of the posterior mean against the truth, the posterior
covariance, NEES :math:`e^T P^{-1} e`, the trace of :math:`P` (the paper's
"error variance"), the squared W2 distance of the posterior to the Dirac at
the truth (:math:`E\|X - x\|^2`), nGSF's solver status, and the time.

Randomness: trial ``t`` of a campaign seeded ``seed`` uses the streams
``SeedSequence(seed, spawn_key=(t,)).spawn(2 + len(FILTER_NAMES))``: stream 0
for the truth and measurements, stream ``1 + k`` for filter ``FILTER_NAMES[k]``
among the first six (gsf ... gsf_mix), stream 7 for the reference particle
filter of the distribution-level metric, and streams 8, 9, 10 for w2map, enkf,
w2map_joint (added later, after the reference, so that no earlier number
changed).  The scores' samples come from ``SeedSequence(seed, spawn_key=(t,
1000 + k))``, a stream of their own: scoring never changes a filter.

Proper scores (:mod:`.scores`), per step against the true state: the energy
score from :data:`~.scores.ENERGY_SAMPLES` (500) samples of the belief (the
posterior mixture, the UKF's Gaussian; for the particle filter 500 of its
regularized posterior particles drawn without replacement), and the log score
:math:`-\log p(x_{\text{true}})` under the posterior mixture, or for the
particle filter under its regularized posterior (the kernel density of its
resampled particles with the jitter kernel :math:`\mathcal N(0, h^2\hat\Sigma)`).

Distribution-level metric (``reference_particles > 0``): a regularized particle
filter with that many particles is run as the reference posterior, fitted by a
``components``-mixture at every step; each filter's belief (its posterior
mixture; the PF's cloud fitted the same way; the UKF's Gaussian) is compared
with it by the mixture-Wasserstein distance
(:func:`~wasserstein_est.w2_mixture`), recorded as ``w2_to_reference``.
The numbers are therefore the same whatever the worker count, the engine,
or which subset of filters is run.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ...types.gaussian import Gaussian, GaussianMixture
from .dynamics import DEFAULT_RK4_STEP, propagate
from .filters import FILTER_NAMES, FilterFailure, RegularizedParticleFilter, make_filter
from .scores import ENERGY_SAMPLES, energy_score, kde_log_score
from ...errors import SolverFailedError
from ...filtering.prediction import EM_BACKENDS
from ...programs.mixture_w2 import w2_mixture
from ...models.measurement import LinearMeasurement
from ...models.nonlinear import NonlinearMeasurement

MEASUREMENTS = ("full", "position", "range", "cubic")
LINEARIZATIONS = ("unscented", "first-order")
NOISES = ("gaussian", "mixture")
EM_INITS = ("belief", "kmeans")  #: EM starts of the mixture filters (predict_monte_carlo's init_params)
DEFAULT_FILTERS = ("gsf", "ngsf", "ngsf_tr", "pf", "ukf")


def _range(x):
    return np.sqrt(x[0] ** 2 + x[1] ** 2)


def _cubic(x):
    return x[0] ** 3


@dataclass(frozen=True)
class DuffingConfig:
    """Settings of the Duffing experiment (the defaults are the README's main job)."""

    steps: int = 20  #: number of measurement updates (20 x 0.5 s = 10 s)
    dt: float = 0.5  #: sample time, seconds (the paper's 0.5 s)
    x0: tuple[float, float] = (0.0, 0.0)  #: nominal initial state; the prior is N(x0, I)
    particles: int = 2000  #: cloud size of the mixture filters
    components: int = 10  #: mixture components (the paper's 10)
    measure: str = "full"  #: "full" (y = x + v), "position" (x1 + v), "range" (|x| + v), "cubic" (x1^3 + v)
    noise_var: float = 0.1  #: measurement noise variance (the paper's 0.1)
    filters: tuple[str, ...] | None = None  #: which filters; default DEFAULT_FILTERS (+ gsf_mix with mixture noise)
    rho: float = 0.1  #: trust-region radius of ngsf_tr, KL(lam || lam_GSF) <= rho
    pf_particles: int = 2000  #: particles of the particle filter
    rk4_step: float = DEFAULT_RK4_STEP  #: RK4 step of the propagation, seconds
    linearization: str = "unscented"  #: per-component linearization of a nonlinear sensor
    em_init: str = "kmeans"  #: EM start of the Monte Carlo prediction: "kmeans" (scikit-learn's) or "belief" (warm)
    em_backend: str = "numpy"  #: EM of the mixture fits: "numpy" (batched, default) or "sklearn" (the reference)
    noise: str = "gaussian"  #: "gaussian": N(0, noise_var I); "mixture": outliers, see outlier_*
    outlier_prob: float = 0.1  #: mixture noise: weight of the outlier component
    outlier_var: float = 2.0  #: mixture noise: variance of the outlier component
    reference_particles: int = 0  #: > 0: run a reference PF this large and report W2 of each belief to it
    seed: int = 0  #: campaign seed

    def __post_init__(self):
        if self.filters is None:
            extra = ("gsf_mix",) if self.noise == "mixture" else ()
            object.__setattr__(self, "filters", DEFAULT_FILTERS + extra)
        else:
            object.__setattr__(self, "filters", tuple(self.filters))
        if self.noise not in NOISES:
            raise ValueError(f"noise must be one of {', '.join(NOISES)}; got {self.noise!r}")
        if not (isinstance(self.outlier_prob, (int, float)) and 0 < self.outlier_prob < 1):
            raise ValueError(f"outlier_prob must be in (0, 1); got {self.outlier_prob!r}")
        if not (isinstance(self.outlier_var, (int, float)) and math.isfinite(self.outlier_var) and self.outlier_var > 0):
            raise ValueError(f"outlier_var must be a positive number; got {self.outlier_var!r}")
        _check_int("steps", self.steps, 1)
        _check_int("particles", self.particles, 1)
        _check_int("components", self.components, 1)
        _check_int("pf_particles", self.pf_particles, 2)
        _check_int("seed", self.seed, 0)
        _check_int("reference_particles", self.reference_particles, 0)
        if 0 < self.reference_particles < self.components:
            raise ValueError(f"reference_particles ({self.reference_particles}) must be 0 or at least components "
                             f"({self.components})")
        if self.components > self.particles:
            raise ValueError(
                f"components ({self.components}) must not exceed particles ({self.particles}): "
                "a mixture cannot be fitted with more components than points"
            )
        for name in ("dt", "noise_var", "rk4_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number; got {v!r}")
        if not (isinstance(self.rho, (int, float)) and math.isfinite(self.rho) and self.rho >= 0):
            raise ValueError(f"rho must be a finite number >= 0; got {self.rho!r}")
        if len(self.x0) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in self.x0):
            raise ValueError(f"x0 must be two finite numbers; got {self.x0!r}")
        if self.linearization not in LINEARIZATIONS:
            raise ValueError(f"linearization must be one of {', '.join(LINEARIZATIONS)}; got {self.linearization!r}")
        if self.em_init not in EM_INITS:
            raise ValueError(f"em_init must be one of {', '.join(EM_INITS)}; got {self.em_init!r}")
        if self.em_backend not in EM_BACKENDS:
            raise ValueError(f"em_backend must be one of {', '.join(EM_BACKENDS)}; got {self.em_backend!r}")
        if self.measure not in MEASUREMENTS:
            raise ValueError(f"measure must be one of {', '.join(MEASUREMENTS)}; got {self.measure!r}")
        if not self.filters:
            raise ValueError("filters must name at least one filter")
        unknown = [f for f in self.filters if f not in FILTER_NAMES]
        if unknown:
            raise ValueError(f"unknown filter(s) {', '.join(unknown)}; choose from {', '.join(FILTER_NAMES)}")
        if len(set(self.filters)) != len(self.filters):
            raise ValueError(f"filters must not repeat a name; got {', '.join(self.filters)}")

    def measurement(self, R=None):
        """The sensor with Gaussian noise: covariance ``R``, by default the noise's own covariance
        (moment-matched, ``(1 - p) noise_var + p outlier_var``, for mixture noise).

        A LinearMeasurement for full/position, a NonlinearMeasurement for range/cubic.
        """
        R = self.noise_covariance() if R is None else R
        if self.measure in ("range", "cubic"):
            return NonlinearMeasurement(_range if self.measure == "range" else _cubic, R, 2)
        C = np.eye(2) if self.measure == "full" else np.array([[1.0, 0.0]])
        return LinearMeasurement(C, R)

    def dim_meas(self) -> int:
        return 2 if self.measure == "full" else 1

    def noise_covariance(self) -> np.ndarray:
        """Covariance of the measurement noise (moment-matched for mixture noise)."""
        var = self.noise_var
        if self.noise == "mixture":
            var = (1 - self.outlier_prob) * self.noise_var + self.outlier_prob * self.outlier_var
        return var * np.eye(self.dim_meas())

    def noise_mixture(self) -> GaussianMixture:
        """The measurement noise as a mixture (one component for Gaussian noise)."""
        m = self.dim_meas()
        if self.noise == "gaussian":
            return GaussianMixture([1.0], np.zeros((1, m)), (self.noise_var * np.eye(m))[None])
        p = self.outlier_prob
        return GaussianMixture([1 - p, p], np.zeros((2, m)),
                               np.stack([self.noise_var * np.eye(m), self.outlier_var * np.eye(m)]))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["x0"], d["filters"] = list(self.x0), list(self.filters)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DuffingConfig":
        d = dict(d)
        d["x0"], d["filters"] = tuple(d["x0"]), tuple(d["filters"])
        return cls(**d)


def _check_int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}; got {v!r}")


def trial_streams(seed: int, trial: int) -> list[np.random.Generator]:
    """The independent random streams of one trial (see the module docstring)."""
    ss = np.random.SeedSequence(seed, spawn_key=(trial,))
    # spawned children depend only on their index: adding streams at the end changes no earlier one
    return [np.random.default_rng(s) for s in ss.spawn(2 + len(FILTER_NAMES))]


REFERENCE_STREAM = 7  #: index of the reference particle filter's stream in :func:`trial_streams`
_FIRST_NAMES = 6  #: filters named before the reference stream was fixed


def filter_stream_index(name: str) -> int:
    """Index in :func:`trial_streams` of filter ``name``'s stream (see the module docstring)."""
    k = FILTER_NAMES.index(name)
    return 1 + k if k < _FIRST_NAMES else 2 + k


def score_stream(seed: int, trial: int, name: str) -> np.random.Generator:
    """The stream of the scores' samples of filter ``name`` in trial ``trial``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial, 1000 + FILTER_NAMES.index(name))))


def belief_scores(est, truth: np.ndarray, rng: np.random.Generator) -> dict:
    """Energy score and log score of one posterior (see the module docstring)."""
    if est.particles is not None:
        pick = rng.choice(est.particles.shape[0], size=min(ENERGY_SAMPLES, est.particles.shape[0]), replace=False)
        es = energy_score(est.particles[pick], truth)
        ls = kde_log_score(est.centers, est.kernel_cov, truth)
    else:
        es = energy_score(est.belief.sample(ENERGY_SAMPLES, rng), truth)
        ls = -float(est.belief.logpdf(truth))
    return {"energy_score": es, "log_score": ls}


def simulate_truth(config: DuffingConfig, rng: np.random.Generator):
    """True states (steps + 1, 2) at t = 0, dt, ... and measurements (steps, m)."""
    meas = config.measurement()
    x = np.asarray(config.x0, float) + rng.standard_normal(2)
    states = [x]
    for _ in range(config.steps):
        x = propagate(x, config.dt, step=config.rk4_step)
        states.append(x)
    states = np.array(states)
    if config.noise == "gaussian":
        noise = rng.standard_normal((config.steps, meas.dim_meas)) * math.sqrt(config.noise_var)
    else:
        noise = config.noise_mixture().sample(config.steps, rng)
    return states, predicted_measurement(meas, states[1:]) + noise


def predicted_measurement(meas, x: np.ndarray) -> np.ndarray:
    """Noise-free measurements of states x (N, 2): C x or g(x)."""
    return meas.g(x) if isinstance(meas, NonlinearMeasurement) else x @ meas.C.T


@dataclass
class FilterTrace:
    """Per-step record of one filter in one trial."""

    means: list = field(default_factory=list)
    covs: list = field(default_factory=list)
    seconds: list = field(default_factory=list)
    extras: list = field(default_factory=list)
    failure: str | None = None
    failed_at: int | None = None


def run_trial(config: DuffingConfig, trial: int, progress=None) -> dict:
    """Run every configured filter on one trial; returns a JSON-serializable record.

    A filter that fails records its failure (message and step) and stops;
    the others go on.  BLAS and OpenMP run single-threaded inside the trial
    (``threadpoolctl``): the arrays are tiny (2 x 2 covariances, 2000-point
    clouds), and on a loaded machine the threads' spin-waiting made each
    scikit-learn fit ~10x slower; parallelism is across trials (workers).
    """
    import scipy.linalg  # noqa: F401  -- load every BLAS/OpenMP library first: threadpoolctl limits only loaded ones
    import sklearn.mixture  # noqa: F401
    from threadpoolctl import threadpool_limits  # a scikit-learn dependency

    with threadpool_limits(limits=1):
        return _run_trial(config, trial, progress)


def _run_trial(config: DuffingConfig, trial: int, progress=None) -> dict:
    streams = trial_streams(config.seed, trial)
    states, ys = simulate_truth(config, streams[0])
    meas = config.measurement()
    prior = Gaussian(np.asarray(config.x0, float), np.eye(2))
    record = {"trial": trial, "truth": states.tolist(), "measurements": ys.tolist(), "filters": {}}
    reference = (_reference_beliefs(config, prior, meas, ys, streams[REFERENCE_STREAM])
                 if config.reference_particles else None)
    for name in config.filters:
        rng = streams[filter_stream_index(name)]
        score_rng = score_stream(config.seed, trial, name)
        flt = make_filter(name, meas, dt=config.dt, rk4_step=config.rk4_step, n_particles=config.particles,
                          n_components=config.components, rho=config.rho, pf_particles=config.pf_particles,
                          linearization=config.linearization, em_init=config.em_init,
                          em_backend=config.em_backend, noise=config.noise_mixture(),
                          noiseless=config.measurement(R=np.zeros((meas.dim_meas, meas.dim_meas))),
                          belief_components=config.components if reference else 0)
        tr = FilterTrace()
        flt.init(prior, rng)
        for k in range(config.steps):
            try:
                est = flt.step(ys[k], rng)
            except FilterFailure as exc:
                tr.failure, tr.failed_at = str(exc), k
                break
            except Exception as exc:  # anything else: recorded for this trial, the campaign goes on
                tr.failure, tr.failed_at = f"{type(exc).__name__}: {exc}", k
                break
            est.extras.update(belief_scores(est, states[k + 1], score_rng))
            if reference is not None and reference[k] is not None:
                try:
                    est.extras["w2_to_reference"] = w2_mixture(est.belief, reference[k])
                except SolverFailedError as exc:
                    est.extras["w2_to_reference_status"] = exc.status
            tr.means.append(est.mean.tolist())
            tr.covs.append(est.cov.tolist())
            tr.seconds.append(est.seconds)
            tr.extras.append(est.extras)
            if progress is not None:
                progress(1)
        if progress is not None and tr.failure is not None:
            progress(config.steps - tr.failed_at)
        record["filters"][name] = asdict(tr)
    return record


def _reference_beliefs(config, prior, meas, ys, rng) -> list:
    """Fitted mixtures of a large reference particle filter, one per step (None after a failure)."""
    ref = RegularizedParticleFilter(meas, config.dt, config.rk4_step, config.reference_particles,
                                    config.noise_mixture(), belief_components=config.components,
                                    em_backend=config.em_backend)
    ref.init(prior, rng)
    out = []
    for k in range(config.steps):
        try:
            out.append(ref.step(ys[k], rng).belief)
        except FilterFailure:
            out.extend([None] * (config.steps - k))
            break
    return out


def step_metrics(record: dict) -> list[dict]:
    """Per-step metric rows of one trial record (one row per filter and step)."""
    truth = np.asarray(record["truth"])
    rows = []
    for name, tr in record["filters"].items():
        for k, (m, P) in enumerate(zip(tr["means"], tr["covs"])):
            m, P = np.asarray(m), np.asarray(P)
            e = m - truth[k + 1]
            try:
                nees = float(e @ np.linalg.solve(P, e))
            except np.linalg.LinAlgError:
                nees = float("inf")
            ex = tr["extras"][k]
            rows.append({
                "trial": record["trial"], "filter": name, "step": k + 1, "status": "ok",
                "err_x1": float(e[0]), "err_x2": float(e[1]), "sq_err": float(e @ e), "nees": nees,
                "trace_P": float(np.trace(P)), "w2sq_to_truth": float(np.trace(P) + e @ e),
                "std_x1": float(np.sqrt(P[0, 0])), "std_x2": float(np.sqrt(P[1, 1])),
                "ngsf_status": ex.get("ngsf_status", ""), "ngsf_objective": ex.get("ngsf_objective", ""),
                "w2_to_reference": ex.get("w2_to_reference", ""),
                "energy_score": ex.get("energy_score", ""), "log_score": ex.get("log_score", ""),
                "seconds": tr["seconds"][k],
            })
        if tr["failure"] is not None:
            rows.append({"trial": record["trial"], "filter": name, "step": tr["failed_at"] + 1,
                         "status": f"failed: {tr['failure']}"})
    return rows
