"""Typed, frozen training configuration with per-env presets and start-up validation.

Static fields (network sizes, step counts) shape the compiled program. Per-run fields
(method weights, learning rates, tau, gamma) live in `RunHyperparams`, a pytree whose
leaves are vmapped with the seeds, so SAC, SACLA and POLYC at several betas and learning
rates are one compiled program.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp

from envs import ENV_NAMES

SAC_DTYPES = ("float32", "bfloat16")
SWEEPABLE = ("actor_lr", "critic_lr", "alpha_lr", "nlf_lr", "wm_lr", "gamma", "tau")
NLF_FORMS = ("abs", "quadratic")
LIE_ESTIMATORS = ("sample", "mean")


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the field."""


# --------------------------------------------------------------------------------------
# Methods are data: (w_r, w_L, w_P) weights of the shaped reward (docs/method.md).


# options of the cert method: ingredients left out (no-*), the true step for its Lie
# derivative (true-lie), a policy paid for steps that contract V (settle), and a policy
# kept smooth in its state (smooth)
CERT_FLAGS = ("no-margin", "no-domain", "no-cex", "true-lie", "settle", "smooth")


@dataclasses.dataclass(frozen=True)
class Method:
    name: str  # "sac", "sacla", "polyc" or "cert"
    beta: float
    flags: tuple[str, ...] = ()  # cert only: the ingredients left out (or the true-step Lie derivative)

    @property
    def label(self) -> str:
        if self.name == "sac":
            return "sac"
        label = f"{self.name}:{self.beta:g}"
        return label + (":" + "+".join(self.flags) if self.flags else "")

    @property
    def weights(self) -> tuple[float, float, float]:
        """(w_r, w_L, w_P) of r' = w_r r + w_L Loss_psi + w_P min(0, -LV); cert trains its
        policy as SACLA(beta) does."""
        if self.name == "sac":
            return (1.0, 0.0, 0.0)
        if self.name in ("sacla", "cert"):
            return (1.0 - self.beta, self.beta, 0.0)
        return (1.0 - self.beta, 0.0, self.beta)

    def certificate_weights(self, kappa: float, smooth_weight: float = 1.0) -> tuple[float, ...]:
        """(kappa, w_domain, w_cex, w_true_lie, w_settle, w_smooth) of the certificate terms
        (core/certificate_loss.py): all 0 but for cert, whose flags switch each one. The
        settle penalty's weight is w_r = 1 - beta: at most a pendulum step's reward, so
        ending an episode never pays."""
        if self.name != "cert":
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        on = set(self.flags)
        return (0.0 if "no-margin" in on else kappa, 0.0 if "no-domain" in on else 1.0,
                0.0 if "no-cex" in on else 1.0, 1.0 if "true-lie" in on else 0.0,
                1.0 - self.beta if "settle" in on else 0.0, smooth_weight if "smooth" in on else 0.0)


def _parse_flags(spec: str, text: str) -> tuple[str, ...]:
    flags = tuple(f.strip() for f in text.split("+") if f.strip())
    unknown = [f for f in flags if f not in CERT_FLAGS]
    if unknown or not flags:
        raise ConfigError(f"methods: {spec!r}: unknown cert option {(unknown or [text])[0]!r}; "
                          f"options: {', '.join(CERT_FLAGS)}, joined with +")
    return tuple(f for f in CERT_FLAGS if f in flags)  # one canonical order, so one label


def parse_method(spec: str) -> Method:
    """'sac', 'sacla:0.5', 'sacla' (beta 0.5), 'polyc:0.5', 'cert:0.5', 'cert:0.5:no-cex+true-lie' -> Method."""
    text = spec.strip().lower()
    name, _, rest = text.partition(":")
    beta_text, _, flag_text = rest.partition(":")
    if name not in ("sac", "sacla", "polyc", "cert"):
        raise ConfigError(
            f"methods: unknown method {spec!r}; use sac, sacla:BETA, polyc:BETA or cert:BETA, BETA in [0, 1]"
        )
    if name == "sac":
        if rest:
            raise ConfigError(f"methods: {spec!r}: sac takes no beta")
        return Method("sac", 0.0)
    if flag_text and name != "cert":
        raise ConfigError(f"methods: {spec!r}: only cert takes options")
    try:
        beta = float(beta_text) if beta_text else 0.5
    except ValueError:
        raise ConfigError(f"methods: {spec!r}: beta {beta_text!r} is not a number") from None
    if not (0.0 <= beta <= 1.0) or math.isnan(beta):
        raise ConfigError(f"methods: {spec!r}: beta must lie in [0, 1], got {beta}")
    return Method(name, beta, _parse_flags(spec, flag_text) if flag_text else ())


def parse_methods(specs: str | list[str] | tuple[str, ...]) -> tuple[Method, ...]:
    items = specs.split(",") if isinstance(specs, str) else list(specs)
    items = [s for s in (i.strip() for i in items) if s]
    if not items:
        raise ConfigError("methods: give at least one method, e.g. sacla:0.5")
    return tuple(parse_method(s) for s in items)


# --------------------------------------------------------------------------------------


def _field(default, help: str):
    """A Config field with its one-line meaning (`sacla-jax config` lists them)."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclasses.dataclass(frozen=True)
class Config:
    env: str = _field("pendulum", "environment: pendulum or fetch_reach")
    methods: tuple[str, ...] = _field(("sacla:0.5",),
                                      "methods side by side: sac, sacla:BETA, polyc:BETA, cert:BETA[:OPTIONS]")
    seeds: int = _field(1, "seeds per method (and sweep point)")
    seed_offset: int = _field(0, "first seed; a run's key depends only on its seed")
    total_steps: int = _field(200_000, "env steps per run")
    # SAC (docs/method.md, "Defaults")
    actor_hidden: tuple[int, ...] = _field((256, 256), "actor MLP widths (ReLU)")
    critic_hidden: tuple[int, ...] = _field((256, 256), "each twin critic's MLP widths (ReLU)")
    actor_lr: float = _field(3e-4, "actor learning rate (Adam); sweepable")
    critic_lr: float = _field(3e-4, "critics' learning rate (Adam); sweepable")
    alpha_lr: float = _field(3e-4, "temperature learning rate (Adam); sweepable")
    gamma: float = _field(0.99, "discount; sweepable")
    tau: float = _field(0.005, "Polyak rate of the target critics; sweepable")
    batch_size: int = _field(256, "replay batch per gradient step")
    buffer_size: int = _field(1_000_000, "replay capacity per run (capped at total_steps)")
    learning_starts: int = _field(100, "random-action steps before the first gradient step")
    init_alpha: float = _field(1.0, "initial SAC temperature (target entropy -|A|)")
    log_std_min: float = _field(-20.0, "policy log-std clip, low")
    log_std_max: float = _field(2.0, "policy log-std clip, high")
    # NLF: the authors' 2x16 tanh with lr 4e-7 can barely move (Adam: at most ~lr a step,
    # 0.08 a weight in 200k steps); 64x64 tanh at 3e-4 learns a usable V (docs/method.md), and
    # is still cheap next to the critics.
    nlf_hidden: tuple[int, ...] = _field((64, 64), "NLF MLP widths (tanh)")
    nlf_lr: float = _field(3e-4, "NLF learning rate (Adam); sweepable")
    nlf_form: str = _field("abs", "abs: |net(x)| + eps (the paper's); quadratic: ||phi(x)-phi(g)||^2 + eps||x-g||^2")
    nlf_eps: float = _field(1e-3, "eps of the NLF form")
    # WM: diagonal Gaussian over the state change x' - x, log-std softly bounded (PETS).
    # The authors' 1x16 at lr 3e-5 needs about 200k steps for the pendulum one-step error
    # this one has after 3k (python -m experiments.wm_defaults; docs/method.md).
    wm_hidden: tuple[int, ...] = _field((64, 64), "world-model MLP widths (ReLU)")
    wm_lr: float = _field(1e-3, "world-model learning rate (Adam); sweepable")
    wm_min_log_std: float = _field(-10.0, "world-model log-std soft bound, low")
    wm_max_log_std: float = _field(0.5, "world-model log-std soft bound, high")
    # The cert methods' NLF terms (core/certificate_loss.py); compiled in only when a method
    # of the program is cert, so the paper's programs are unchanged.
    cert_kappa: float = _field(0.1, "cert: the decrease margin: V(F(x)) <= (1 - kappa) V(x)")
    cert_domain_batch: int = _field(256, "cert: certificate-domain samples per NLF step")
    cert_cex_batch: int = _field(256, "cert: counterexamples kept and moved per run")
    cert_cex_step: float = _field(0.01, "cert: counterexample ascent step, a fraction of the domain width")
    cert_cex_refresh: float = _field(0.05, "cert: share of counterexamples redrawn each step")
    cert_smooth_weight: float = _field(1.0, "cert:BETA:smooth: weight of the actor's smoothness loss")
    cert_smooth_noise: float = _field(0.01, "cert:BETA:smooth: std of the state perturbation it compares with")
    # Lie derivative: "sample" draws lie_samples WM next states (the paper's estimator);
    # "mean" uses the WM mean once (cheap variant).
    lie_estimator: str = _field("sample", "Lie derivative from WM draws (sample, the paper's) or the WM mean (mean)")
    lie_samples: int = _field(4, "WM draws K per Lie derivative")
    # Loop
    log_every: int = _field(1_000, "steps per metrics.jsonl row")
    checkpoint_every: int = _field(10_000, "steps between checkpoints")
    eval_every: int = _field(10_000, "steps between in-training ROA evaluations")
    # In-training ROA estimators (docs/method.md, "Evaluation"). Fetch's true estimator settles the arm
    # for every grid point, too slow to repeat during training on a CPU.
    eval_estimators: tuple[str, ...] = _field(("wm_sample", "wm_mean", "true"),
                                              "in-training ROA estimators: wm_sample, wm_mean, true ([] for none)")
    matmul_precision: str = _field("highest", "highest: float32 matmuls; default: TF32 on recent NVIDIA GPUs")
    # Compute dtype of the actor and twin critics (their matmuls and activations), the
    # largest arrays of a step: "bfloat16" halves their memory traffic, 1.26x at 320
    # pendulum runs on an H100 (1.05x at 20; docs/performance.md). Their parameters, Adam moments and
    # losses, the NLF, the WM and the Lie derivatives stay float32 (LV differences of V
    # are rounding-level even there). Changes the numerics: pendulum ROA % about 10 points
    # lower at 20k (9 seeds, docs/performance.md); slower on a CPU (0.91x).
    sac_dtype: str = _field("float32", "compute dtype of the actor and critics: float32 or bfloat16")
    max_devices: int = _field(0, "devices the runs are sharded over (0: all local devices)")
    # Every block of runs_block runs is trained by the same single-device program (core/
    # trainer.py, _blocked_chunk), so on a CPU a run's bits do not depend on the runs beside
    # it or the device count (docs/reliability.md). 0 vmaps one program over all runs,
    # SPMD over the devices: faster on a GPU, but a run's bits then depend on the layout.
    runs_block: int = _field(-1, "runs per compiled block (0: one program over all runs; -1: 1 on a CPU, else 0)")
    # Hyperparameter grid, one program: ((field, (v1, v2, ...)), ...) over SWEEPABLE fields.
    # Runs = methods x every combination x seeds; a run's label carries its combination.
    sweep: tuple = _field((), "hyperparameter grid in one program, e.g. --sweep nlf_lr=1e-4,1e-3")

    # ---------------------------------------------------------------- derived
    @property
    def method_objs(self) -> tuple[Method, ...]:
        return parse_methods(self.methods)

    @property
    def sweep_points(self) -> list[dict[str, float]]:
        """Every combination of the sweep grid ([{}] without a sweep)."""
        points = [{}]
        for field, values in self.sweep:
            points = [{**p, field: float(v)} for p in points for v in values]
        return points

    @property
    def certificate_terms(self) -> bool:
        """Whether the program computes the cert methods' NLF terms (some method is cert)."""
        return any(m.name == "cert" for m in self.method_objs)

    @property
    def true_lie_terms(self) -> bool:
        """Whether the program steps the true env inside the NLF update (a cert run with true-lie)."""
        return any(m.name == "cert" and "true-lie" in m.flags for m in self.method_objs)

    @property
    def settle_terms(self) -> bool:
        """Whether the program computes the settle penalty of the shaped reward (a cert run with settle)."""
        return any(m.name == "cert" and "settle" in m.flags for m in self.method_objs)

    @property
    def smooth_terms(self) -> bool:
        """Whether the program computes the actor's smoothness loss (a cert run with smooth)."""
        return any(m.name == "cert" and "smooth" in m.flags for m in self.method_objs)

    @property
    def num_runs(self) -> int:
        return len(self.methods) * len(self.sweep_points) * self.seeds

    @property
    def buffer_capacity(self) -> int:
        return min(self.buffer_size, self.total_steps)

    def runs(self) -> list[dict[str, Any]]:
        """One row per run, method-major: index, method label, beta, seed."""
        rows = []
        for method in self.method_objs:
            for point in self.sweep_points:
                suffix = "".join(f" {k}={v:g}" for k, v in point.items())
                for s in range(self.seeds):
                    rows.append(
                        {
                            "run": len(rows),
                            "method": method.label + suffix,
                            "beta": method.beta,
                            "seed": self.seed_offset + s,
                            **point,
                        }
                    )
        return rows

    # ---------------------------------------------------------------- validation
    def validate(self) -> Config:
        """Raise ConfigError naming the first bad field; return self when all is well."""
        if self.env not in ENV_NAMES:
            raise ConfigError(f"env: unknown environment {self.env!r}; valid: {', '.join(ENV_NAMES)}")
        parse_methods(self.methods)
        self._check_counts()
        self._check_numbers()
        self._check_choices()
        return self

    def _check_counts(self) -> None:
        _int_at_least("seeds", self.seeds, 1)
        _int_at_least("seed_offset", self.seed_offset, 0)
        _int_at_least("total_steps", self.total_steps, 1)
        _int_at_least("batch_size", self.batch_size, 1)
        _int_at_least("buffer_size", self.buffer_size, 1)
        _int_at_least("learning_starts", self.learning_starts, 1)
        _int_at_least("lie_samples", self.lie_samples, 1)
        _int_at_least("cert_domain_batch", self.cert_domain_batch, 1)
        _int_at_least("cert_cex_batch", self.cert_cex_batch, 1)
        _int_at_least("max_devices", self.max_devices, 0)
        _int_at_least("runs_block", self.runs_block, -1)
        for name in ("log_every", "checkpoint_every", "eval_every"):
            _int_at_least(name, getattr(self, name), 1)
        if self.total_steps <= self.learning_starts:
            raise ConfigError(
                f"total_steps: {self.total_steps} must exceed learning_starts "
                f"({self.learning_starts}), or no gradient step is ever taken"
            )
        if self.batch_size > self.buffer_capacity:
            raise ConfigError(
                f"batch_size: {self.batch_size} exceeds the buffer capacity "
                f"{self.buffer_capacity} (min of buffer_size and total_steps)"
            )

    def _check_numbers(self) -> None:
        for name in ("actor_lr", "critic_lr", "alpha_lr", "nlf_lr", "wm_lr", "init_alpha"):
            _positive_float(name, getattr(self, name))
        _in_range("gamma", self.gamma, 0.0, 1.0, include_high=False)
        _in_range("tau", self.tau, 0.0, 1.0, include_low=False)
        _positive_float("nlf_eps", self.nlf_eps, allow_zero=False)
        _in_range("cert_kappa", self.cert_kappa, 0.0, 1.0, include_high=False)
        _in_range("cert_cex_step", self.cert_cex_step, 0.0, 1.0)
        _in_range("cert_cex_refresh", self.cert_cex_refresh, 0.0, 1.0)
        _positive_float("cert_smooth_weight", self.cert_smooth_weight)
        _positive_float("cert_smooth_noise", self.cert_smooth_noise, allow_zero=False)
        for name in ("actor_hidden", "critic_hidden", "nlf_hidden", "wm_hidden"):
            widths = getattr(self, name)
            if not isinstance(widths, tuple) or not widths or not all(
                isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in widths
            ):
                raise ConfigError(f"{name}: need a non-empty tuple of positive ints, got {widths!r}")
        for name in ("log_std_min", "log_std_max", "wm_min_log_std", "wm_max_log_std"):
            _finite_float(name, getattr(self, name))
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(
                f"log_std_min: {self.log_std_min} must be below log_std_max {self.log_std_max}"
            )
        if not self.wm_min_log_std < self.wm_max_log_std:
            raise ConfigError(
                f"wm_min_log_std: {self.wm_min_log_std} must be below wm_max_log_std "
                f"{self.wm_max_log_std}"
            )

    def _check_choices(self) -> None:
        if self.nlf_form not in NLF_FORMS:
            raise ConfigError(f"nlf_form: {self.nlf_form!r}; allowed: {', '.join(NLF_FORMS)}")
        if self.lie_estimator not in LIE_ESTIMATORS:
            raise ConfigError(
                f"lie_estimator: {self.lie_estimator!r}; allowed: {', '.join(LIE_ESTIMATORS)}"
            )
        unknown = [e for e in self.eval_estimators if e not in ("wm_sample", "wm_mean", "true")]
        if unknown or not isinstance(self.eval_estimators, tuple):
            raise ConfigError(
                f"eval_estimators: {self.eval_estimators!r}; allowed: a tuple of wm_sample, wm_mean, true"
            )
        _check_sweep(self.sweep)
        if self.matmul_precision not in ("default", "high", "highest"):
            raise ConfigError(
                f"matmul_precision: {self.matmul_precision!r}; allowed: default, high, highest"
            )
        if self.sac_dtype not in SAC_DTYPES:
            raise ConfigError(f"sac_dtype: {self.sac_dtype!r}; allowed: {', '.join(SAC_DTYPES)}")

    # ---------------------------------------------------------------- (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown config field; known: {', '.join(fields)}")
        values = {}
        for name, value in data.items():
            default = fields[name].default
            if name == "sweep":  # JSON lists back to nested tuples
                value = tuple((f, tuple(v)) for f, v in value) if isinstance(value, list | tuple) else value
            values[name] = tuple(value) if isinstance(default, tuple) and isinstance(value, list) else value
        return cls(**values).validate()

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes).validate()


def field_table(config: Config | None = None) -> list[tuple[str, str, str, str]]:
    """(name, type, value, meaning) of every Config field: `config`'s values, or the
    defaults (what `sacla-jax config` prints)."""
    config = config or Config()
    rows = []
    for f in dataclasses.fields(Config):
        value = getattr(config, f.name)
        shown = json.dumps(list(value) if isinstance(value, tuple) else value)
        rows.append((f.name, str(f.type).replace("typing.", ""), shown, f.metadata.get("help", "")))
    return rows


def read_config_file(path) -> dict[str, Any]:
    """A config file's fields: JSON (.json) or TOML (.toml), a table of Config fields. A
    top-level "about" string (a note to the reader) is dropped; the values are checked by
    Config.from_dict with the rest."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"--config: cannot read {path}: {err}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        kind = "TOML" if path.suffix == ".toml" else "JSON"
        raise ConfigError(f"--config: {path} is not valid {kind}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config: {path} must hold a table of config fields, got {type(data).__name__}")
    data.pop("about", None)
    return data


def _check_sweep(sweep) -> None:
    if not isinstance(sweep, tuple):
        raise ConfigError(f"sweep: need ((field, (values...)), ...), got {sweep!r}")
    seen = set()
    for item in sweep:
        if not (isinstance(item, tuple | list) and len(item) == 2 and isinstance(item[1], tuple | list)):
            raise ConfigError(f"sweep: need (field, (values...)) pairs, got {item!r}")
        field, values = item
        if field not in SWEEPABLE:
            raise ConfigError(f"sweep: {field!r} cannot be swept; sweepable: {', '.join(SWEEPABLE)}")
        if field in seen:
            raise ConfigError(f"sweep: {field!r} given twice; list all its values once, e.g. {field}=V1,V2")
        if not values:
            raise ConfigError(f"sweep: {field!r} has no values, e.g. {field}=V1,V2")
        seen.add(field)
        repeated = sorted({v for v in values if list(values).count(v) > 1})
        if repeated:  # the same runs twice, under the same label
            raise ConfigError(f"sweep: {field} lists {', '.join(str(v) for v in repeated)} more than once")
        for v in values:
            if field in ("gamma",):
                _in_range(f"sweep {field}", v, 0.0, 1.0, include_high=False)
            elif field == "tau":
                _in_range(f"sweep {field}", v, 0.0, 1.0, include_low=False)
            else:
                _positive_float(f"sweep {field}", v)


def _int_at_least(name: str, value: Any, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise ConfigError(f"{name}: must be an integer, got {value!r}")
    if value < low:
        raise ConfigError(f"{name}: must be >= {low}, got {value}")


def _positive_float(name: str, value: Any, allow_zero: bool = False) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool) or math.isnan(value):
        raise ConfigError(f"{name}: must be a number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero) or math.isinf(value):
        raise ConfigError(f"{name}: must be a positive finite number, got {value}")


def _finite_float(name: str, value: Any) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ConfigError(f"{name}: must be a finite number, got {value!r}")


def _in_range(name, value, low, high, include_low=True, include_high=True) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool) or math.isnan(value):
        raise ConfigError(f"{name}: must be a number, got {value!r}")
    ok_low = value >= low if include_low else value > low
    ok_high = value <= high if include_high else value < high
    if not (ok_low and ok_high):
        lo, hi = ("[" if include_low else "("), ("]" if include_high else ")")
        raise ConfigError(f"{name}: must lie in {lo}{low}, {high}{hi}, got {value}")


PRESETS: dict[str, dict[str, Any]] = {
    "pendulum": {"env": "pendulum", "total_steps": 200_000},
    "fetch_reach": {
        "env": "fetch_reach",
        "total_steps": 320_000,
        # In training, no true estimator by default: one Fetch step per run per point (2 x
        # 4,913 points) is about 2 minutes per evaluation on a 2-core CPU. On a GPU, add it
        # with --set 'eval_estimators=["wm_sample","wm_mean","true"]'.
        "eval_estimators": ("wm_sample", "wm_mean"),
    },
}


def preset(env: str, **overrides) -> Config:
    """The paper-era defaults for `env`, with overrides, validated."""
    if env not in PRESETS:
        raise ConfigError(f"env: unknown environment {env!r}; valid: {', '.join(ENV_NAMES)}")
    return Config.from_dict({**PRESETS[env], **overrides})


# --------------------------------------------------------------------------------------
# Per-run hyperparameters: pytree leaves, vmapped together with the seeds.


class RunHyperparams(NamedTuple):
    w_r: jnp.ndarray
    w_L: jnp.ndarray
    w_P: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray
    actor_lr: jnp.ndarray
    critic_lr: jnp.ndarray
    alpha_lr: jnp.ndarray
    nlf_lr: jnp.ndarray
    wm_lr: jnp.ndarray
    # the cert methods' NLF terms (Method.certificate_weights); 0 for the paper's methods
    kappa: jnp.ndarray = 0.0
    w_domain: jnp.ndarray = 0.0
    w_cex: jnp.ndarray = 0.0
    w_true_lie: jnp.ndarray = 0.0
    w_settle: jnp.ndarray = 0.0  # the shaped reward's settle penalty (cert:BETA:settle)
    w_smooth: jnp.ndarray = 0.0  # the actor's smoothness loss (cert:BETA:smooth)


def run_hyperparams(config: Config) -> RunHyperparams:
    """Stacked per-run hyperparameters, method-major (matches Config.runs())."""
    rows = config.runs()
    methods = {m.label: m for m in config.method_objs}
    of_run = [methods[r["method"].split(" ")[0]] for r in rows]
    w = jnp.asarray([m.weights for m in of_run], jnp.float32)
    c = jnp.asarray([m.certificate_weights(config.cert_kappa, config.cert_smooth_weight) for m in of_run],
                    jnp.float32)
    per_run = lambda field: jnp.asarray([r.get(field, getattr(config, field)) for r in rows], jnp.float32)
    return RunHyperparams(
        w_r=w[:, 0],
        w_L=w[:, 1],
        w_P=w[:, 2],
        **{field: per_run(field) for field in SWEEPABLE},
        kappa=c[:, 0],
        w_domain=c[:, 1],
        w_cex=c[:, 2],
        w_true_lie=c[:, 3],
        w_settle=c[:, 4],
        w_smooth=c[:, 5],
    )
