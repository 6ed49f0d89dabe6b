"""Frozen configuration dataclasses, one per command: the only place defaults live.

The CLI builds one of these from its options and hands it to ONE library function. Every
output folder gets the resolved config as ``config.json`` (:func:`write_config`), and every
checkpoint stores the config that made it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from dsdtool.errors import ConfigError


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a config dataclass (paths as strings)."""

    def conv(v):
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if dataclasses.is_dataclass(v) and not isinstance(v, type):  # nested configs (detectors)
            return to_dict(v)
        return v

    return {f.name: conv(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def write_config(cfg, folder: Path, name: str = "config.json") -> Path:
    """Write the resolved ``cfg`` as JSON into ``folder`` (atomically) and return the path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = {"command": type(cfg).__name__, **to_dict(cfg)}
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def parse_split_ref(text: str, field: str) -> tuple[str, str]:
    """Parse ``DATASET:SPLIT`` (e.g. ``kitti:eigen``) into its two parts."""
    parts = text.split(":")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"{field}: expected DATASET:SPLIT (e.g. synth_kitti:test_clear), got {text!r}")
    return parts[0], parts[1]


# --- eval ood -----------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalOODConfig:
    """`dsdtool eval ood`: OOD metrics per (detector, variant) from a scores file."""

    scores: Path
    id_ref: tuple[str, str]
    ood_refs: tuple[tuple[str, str], ...]
    convention: str = "dsdtool"
    out: Path | None = None
    detector: str | None = None


# --- report tables / report plots ---------------------------------------------------------


def _check_report_common(cfg, command: str) -> None:
    """Option checks shared by the report configs (ConfigError naming the option)."""
    from dsdtool.metrics.ood import CONVENTIONS

    if not 0 <= cfg.layer <= 4:
        raise ConfigError(f"--layer: expected 0..4 (the I2I input X0..X4), got {cfg.layer}")
    if not cfg.aggregate or "-" in cfg.aggregate:
        raise ConfigError(f"--aggregate: expected a name such as mean (the variant suffix of X3-mean), got {cfg.aggregate!r}")
    if cfg.convention not in CONVENTIONS:
        raise ConfigError(f"--convention: {cfg.convention!r} is not one of {', '.join(CONVENTIONS)}")
    seen = set()
    for det, var in cfg.variants:
        if not det or not var or det in seen:
            raise ConfigError(f"--variant: expected DETECTOR=VARIANT once per detector (e.g. ssd=X4), got {det}={var}")
        seen.add(det)
    if (cfg.scores is not None or getattr(cfg, "runs", ())) and (cfg.id_ref is None or not cfg.ood_refs):
        raise ConfigError(f"`dsdtool {command}`: --id DATASET:SPLIT and at least one --ood DATASET:SPLIT are needed with scores")


@dataclass(frozen=True)
class ReportTablesConfig:
    """`dsdtool report tables`: per-layer / per-method OOD tables and metric-CSV tables."""

    out: Path
    scores: Path | None = None
    runs: tuple[Path, ...] = ()
    id_ref: tuple[str, str] | None = None
    ood_refs: tuple[tuple[str, str], ...] = ()
    layer: int = 3
    aggregate: str = "mean"
    convention: str = "dsdtool"
    variants: tuple[tuple[str, str], ...] = ()
    bootstrap: int = 0
    ci: float = 0.95
    seed: int = 0
    depth: tuple[Path, ...] = ()
    stereo: tuple[Path, ...] = ()
    scale: tuple[Path, ...] = ()

    def __post_init__(self):
        _check_report_common(self, "report tables")
        if self.scores is not None and self.runs:
            raise ConfigError("--scores and --runs: give one scores file, or several with --runs, not both")
        if len(self.runs) == 1:
            raise ConfigError("--runs: mean ± std needs at least two scores files; use --scores for one")
        if len(set(self.runs)) != len(self.runs):
            raise ConfigError("--runs: the same file is listed twice; each run must be its own scores file")
        if self.bootstrap < 0:
            raise ConfigError(f"--bootstrap: expected a number of resamples >= 0, got {self.bootstrap}")
        if self.bootstrap and self.runs:
            raise ConfigError("--bootstrap and --runs: choose one kind of spread (CI of one run, or std over runs)")
        if not 0.0 < self.ci < 1.0:
            raise ConfigError(f"--ci: expected a coverage in (0, 1) such as 0.95, got {self.ci}")
        if self.scores is None and not self.runs and not (self.depth or self.stereo or self.scale):
            raise ConfigError("`dsdtool report tables`: nothing to tabulate; give --scores (or --runs) and/or --depth, --stereo, --scale CSVs")


@dataclass(frozen=True)
class ReportPlotsConfig:
    """`dsdtool report plots`: ROC, histogram, severity and example-map figures."""

    out: Path
    scores: Path
    id_ref: tuple[str, str] | None = None
    ood_refs: tuple[tuple[str, str], ...] = ()
    layer: int = 3
    aggregate: str = "mean"
    convention: str = "dsdtool"
    variants: tuple[tuple[str, str], ...] = ()
    examples: Path | None = None
    n_examples: int = 4
    dpi: int = 110

    def __post_init__(self):
        _check_report_common(self, "report plots")
        if self.n_examples < 1:
            raise ConfigError(f"--n-examples: expected >= 1, got {self.n_examples}")
        if not 30 <= self.dpi <= 600:
            raise ConfigError(f"--dpi: expected 30..600, got {self.dpi}")


# --- detectors: train-i2i, baselines fit/score, score -------------------------------------

LAYER_NAMES = ("X0", "X1", "X2", "X3", "X4")
I2I_AGGREGATIONS = ("mean", "median", "p95")
I2I_TEST_MODES = ("eval", "pix2pix")
I2I_DISP_SCALES = ("auto", "none")
SSD_VARIANTS = ("contrastive", "pooled")
SSD_COVARIANCES = ("ledoit_wolf", "empirical")
SSD_BACKBONES = ("resnet18", "convnet")


def parse_layers(text: str, field: str = "--layer") -> tuple[str, ...]:
    """Parse ``3``, ``X3``, ``0,2,3`` or ``all`` into layer names (``X0``..``X4``), in order."""
    text = str(text).strip()
    if text.lower() == "all":
        return LAYER_NAMES
    out = []
    for part in (p.strip() for p in text.split(",")):
        name = part.upper() if part.upper().startswith("X") else f"X{part}"
        if name not in LAYER_NAMES:
            raise ConfigError(f"{field}: expected 0..4, X0..X4, a comma list of them or 'all', got {part!r}")
        if name not in out:
            out.append(name)
    if not out:
        raise ConfigError(f"{field}: expected 0..4, X0..X4, a comma list of them or 'all', got {text!r}")
    return tuple(sorted(out))


def _positive(cfg, *names: str, allow_zero: tuple[str, ...] = ()) -> None:
    for n in names:
        v = getattr(cfg, n)
        if v < 0 or (v == 0 and n not in allow_zero):
            raise ConfigError(f"{n}: expected a positive value, got {v}")


def _check_size(cfg, h: str, w: str, multiple: int, why: str) -> None:
    hv, wv = getattr(cfg, h), getattr(cfg, w)
    if hv < multiple or wv < multiple or hv % multiple or wv % multiple:
        raise ConfigError(f"{h}x{w}: expected multiples of {multiple} ({why}), got {hv}x{wv}")


@dataclass(frozen=True)
class I2IConfig:
    """The seed method's translator (pix2pix cGAN) for one layer X_i -> X_N (disparity).

    Defaults follow pix2pix / the seed: 200 epochs (100 constant + 100 linear decay), Adam
    2e-4 beta1 0.5, lambda_L1 100, vanilla GAN, unet + basic PatchGAN, BatchNorm, dropout.
    Deviation: batch 8 (pix2pix: 1) so the BatchNorm running statistics used at scoring
    (test_mode "eval") match the training-time batch statistics. num_downs 0 = auto.
    """

    layer: str = "X3"
    epochs: int = 200
    decay_epochs: int = 100
    batch_size: int = 8
    lr: float = 2e-4
    beta1: float = 0.5
    lambda_l1: float = 100.0
    ngf: int = 64
    ndf: int = 64
    n_layers_d: int = 3
    num_downs: int = 0
    adapter_channels: int = 64
    dropout: bool = True
    test_mode: str = "eval"
    aggregations: tuple[str, ...] = I2I_AGGREGATIONS
    disp_scale: str = "auto"  # target B = 2·clip(X_N / s, 0, 1) − 1; auto: s = p99.9 of the ID disparity

    def __post_init__(self):
        if self.layer not in LAYER_NAMES:
            raise ConfigError(f"layer: expected one of {', '.join(LAYER_NAMES)}, got {self.layer!r}")
        _positive(self, "epochs", "batch_size", "lr", "ngf", "ndf", "n_layers_d", "adapter_channels")
        _positive(self, "decay_epochs", "lambda_l1", "num_downs", allow_zero=("decay_epochs", "lambda_l1", "num_downs"))
        if self.decay_epochs > self.epochs:
            raise ConfigError(f"decay_epochs: {self.decay_epochs} exceeds epochs {self.epochs}")
        if self.num_downs and not 2 <= self.num_downs <= 8:
            raise ConfigError(f"num_downs: expected 2..8 or 0 (auto), got {self.num_downs}")
        if not 0.0 <= self.beta1 < 1.0:
            raise ConfigError(f"beta1: expected [0, 1), got {self.beta1}")
        if self.test_mode not in I2I_TEST_MODES:
            raise ConfigError(f"test_mode: expected one of {', '.join(I2I_TEST_MODES)}, got {self.test_mode!r}")
        if self.disp_scale not in I2I_DISP_SCALES:
            raise ConfigError(f"disp_scale: expected one of {', '.join(I2I_DISP_SCALES)}, got {self.disp_scale!r}")
        bad = [a for a in self.aggregations if a not in I2I_AGGREGATIONS]
        if bad or not self.aggregations:
            raise ConfigError(f"aggregations: expected some of {', '.join(I2I_AGGREGATIONS)}, got {list(self.aggregations)}")


@dataclass(frozen=True)
class VAEConfig:
    """Self-Oracle (Stocco et al. 2020): MLP VAE on the downscaled image, score = ||x - x^||_2.

    Defaults are the reference's (testingautomated-usi/selforacle): 80x160x3 input, one
    512-unit hidden layer, latent 2, Adam (Keras default lr 1e-3), batch 32, 2 epochs, and
    NO KL term (kl_weight 0: the reference trains on reconstruction MSE only).
    """

    image_height: int = 80
    image_width: int = 160
    hidden: int = 512
    latent_dim: int = 2
    kl_weight: float = 0.0
    epochs: int = 2
    batch_size: int = 32
    lr: float = 1e-3

    def __post_init__(self):
        _positive(self, "image_height", "image_width", "hidden", "latent_dim", "epochs", "batch_size", "lr")
        _positive(self, "kl_weight", allow_zero=("kl_weight",))


@dataclass(frozen=True)
class LRConfig:
    """Likelihood regret (Xiao et al. 2020): DCGAN VAE with a 256-way per-pixel decoder.

    Training defaults are the reference's (train_pixel.py: Adam 3e-4, wd 3e-5, 200 epochs,
    batch 128, nz 100, ngf 32, beta 1); the image is X0 resized to image_height x image_width
    (32x32, the reference's CIFAR setting). Score-time: ``steps`` Adam steps (lr 2e-4, wd 5e-5)
    on a copy of the encoder per image, NLL by importance weighting with
    ``importance_samples`` samples (reference: 1000 = 200 x 5) decoded ``sample_chunk`` at a time
    (memory only; the reference decodes 200 at a time).
    ``parallel_images`` images are optimised at once (independent encoder copies).
    """

    image_height: int = 32
    image_width: int = 32
    nz: int = 100
    ngf: int = 32
    epochs: int = 200
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 3e-5
    beta: float = 1.0
    steps: int = 100
    step_lr: float = 2e-4
    step_weight_decay: float = 5e-5
    importance_samples: int = 1000
    sample_chunk: int = 50
    parallel_images: int = 16

    def __post_init__(self):
        short, long_ = sorted((self.image_height, self.image_width))
        k = max(short.bit_length() - 3, 0)
        if short < 8 or short & (short - 1) or long_ % (2 ** k):
            raise ConfigError(f"image_height x image_width: the short side must be a power of two >= 8 and the "
                              f"long side a multiple of short/4 (DCGAN VAE), got {self.image_height}x{self.image_width}")
        _positive(self, "nz", "ngf", "epochs", "batch_size", "lr", "importance_samples", "sample_chunk", "parallel_images")
        _positive(self, "weight_decay", "beta", "steps", "step_lr", "step_weight_decay",
                  allow_zero=("weight_decay", "beta", "steps", "step_weight_decay"))


@dataclass(frozen=True)
class SSDConfig:
    """SSD (Sehwag et al. 2021): Mahalanobis distance in a self-supervised feature space.

    ``contrastive``: a SimCLR encoder trained on the ID predicted disparity maps (resized to
    image_height x image_width), features L2-normalised then standardised, k-means ``clusters``
    (1 as the reference), squared Mahalanobis distance to the nearest cluster with a
    Ledoit-Wolf covariance (``empirical`` = the reference's biased covariance + pinv).
    ``pooled``: the same statistics on the MDE's global-average-pooled ``pooled_layers``.
    """

    variants: tuple[str, ...] = SSD_VARIANTS
    image_height: int = 96
    image_width: int = 320
    backbone: str = "resnet18"
    width: int = 32
    proj_dim: int = 128
    temperature: float = 0.5
    epochs: int = 100
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-6
    clusters: int = 1
    covariance: str = "ledoit_wolf"
    pooled_layers: tuple[str, ...] = ("X4",)

    def __post_init__(self):
        bad = [v for v in self.variants if v not in SSD_VARIANTS]
        if bad or not self.variants:
            raise ConfigError(f"variants: expected some of {', '.join(SSD_VARIANTS)}, got {list(self.variants)}")
        _check_size(self, "image_height", "image_width", 16, "the encoder downsamples 16x")
        _positive(self, "width", "proj_dim", "temperature", "epochs", "lr", "clusters")
        _positive(self, "weight_decay", allow_zero=("weight_decay",))
        if self.batch_size < 2:
            raise ConfigError(f"batch_size: SimCLR needs >= 2 images a batch (negatives), got {self.batch_size}")
        if self.backbone not in SSD_BACKBONES:
            raise ConfigError(f"backbone: expected one of {', '.join(SSD_BACKBONES)}, got {self.backbone!r}")
        if self.covariance not in SSD_COVARIANCES:
            raise ConfigError(f"covariance: expected one of {', '.join(SSD_COVARIANCES)}, got {self.covariance!r}")
        bad = [x for x in self.pooled_layers if x not in LAYER_NAMES[1:]]
        if bad or not self.pooled_layers:
            raise ConfigError(f"pooled_layers: expected some of X1..X4, got {list(self.pooled_layers)}")


@dataclass(frozen=True)
class TSConfig:
    """Self-teaching (Poggi et al. 2020): a Monodepth2 student with a log-sigma head.

    Trained on the teacher's disparity (the cached X_N) from X0 with
    L = |mu - d_T| / sigma + log sigma at each decoder scale in ``scales`` (upsampled to the
    full resolution); score = mean sigma over the image. Optimiser as Monodepth2: Adam 1e-4,
    batch 12, 20 epochs, step decay x0.1 after 15.
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    num_layers: int = 18

    def __post_init__(self):
        _positive(self, "epochs", "batch_size", "lr", "step_epochs", "gamma")
        if not self.scales or any(s not in (0, 1, 2, 3) for s in self.scales):
            raise ConfigError(f"scales: expected some of 0, 1, 2, 3, got {list(self.scales)}")
        if self.num_layers != 18:
            raise ConfigError(f"num_layers: the Monodepth2 student is ResNet-18 here, got {self.num_layers}")


def _parse_value(text: str, default, field: str):
    """Parse one ``--opt`` value to the type of the field's default."""
    try:
        if isinstance(default, bool):
            low = text.strip().lower()
            if low not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(text)
            return low in ("1", "true", "yes")
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, tuple):
            items = [x.strip() for x in text.split(",") if x.strip()]
            if default and isinstance(default[0], int):
                return tuple(int(x) for x in items)
            return tuple(items)
        return text
    except ValueError:
        raise ConfigError(f"--opt {field}: cannot read {text!r} as {type(default).__name__}") from None


def apply_options(cfg, options: dict, *, allowed: tuple[str, ...] | None = None, what: str = "--opt"):
    """A copy of config ``cfg`` with ``options`` (field -> str or typed value) applied.

    Unknown fields (or fields outside ``allowed``) raise ConfigError listing the valid ones.
    """
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    valid = tuple(allowed) if allowed is not None else tuple(fields)
    changes = {}
    for key, value in options.items():
        name = key.replace("-", "_")
        if name not in fields or name not in valid:
            raise ConfigError(f"{what} {key}: not an option of {type(cfg).__name__}; valid: {', '.join(valid) or 'none'}")
        default = getattr(cfg, name)
        changes[name] = _parse_value(value, default, name) if isinstance(value, str) else value
    return dataclasses.replace(cfg, **changes) if changes else cfg


def parse_opt_pairs(pairs, field: str = "--opt") -> dict:
    """``["steps=10", "clusters=3"]`` -> {"steps": "10", "clusters": "3"}."""
    out = {}
    for item in pairs or ():
        if "=" not in item:
            raise ConfigError(f"{field}: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


@dataclass(frozen=True)
class TrainI2IConfig:
    """`dsdtool train-i2i`: one I2I per layer in ``layers`` from a training cache."""

    cache: Path
    out: Path
    layers: tuple[str, ...] = ("X3",)
    i2i: I2IConfig = dataclasses.field(default_factory=I2IConfig)
    val_cache: Path | None = None
    init_from: Path | None = None
    tpr: float = 0.95
    device: str = "cpu"
    seed: int = 0
    restart: bool = False

    def __post_init__(self):
        if not self.layers or any(x not in LAYER_NAMES for x in self.layers):
            raise ConfigError(f"--layer: expected some of {', '.join(LAYER_NAMES)}, got {list(self.layers)}")
        if self.init_from is not None and self.layers != ("X0",):
            raise ConfigError("--init-from: a published pix2pix generator takes the 3-channel image: use it with --layer 0 only")
        if not 0.0 < self.tpr <= 1.0:
            raise ConfigError(f"--tpr: expected (0, 1], got {self.tpr}")


@dataclass(frozen=True)
class BaselineFitConfig:
    """`dsdtool baselines fit NAME`: fit one baseline detector on an ID training cache."""

    name: str
    cache: Path
    out: Path
    detector: object = None
    val_cache: Path | None = None
    tpr: float = 0.95
    device: str = "cpu"
    seed: int = 0
    restart: bool = False

    def __post_init__(self):
        if not 0.0 < self.tpr <= 1.0:
            raise ConfigError(f"--tpr: expected (0, 1], got {self.tpr}")


@dataclass(frozen=True)
class ScoreConfig:
    """`dsdtool score` / `dsdtool baselines score`: per-image OOD scores of one cache.

    ``options``: score-time overrides of the detector's config (e.g. LR ``steps``);
    ``maps``: folder for per-pixel maps (i2i, ts); ``threshold_from``: an ID validation
    scores.csv or a thresholds JSON, giving the 95 %-TPR operating point per variant.
    """

    cache: Path
    detector: str
    model: Path
    out: Path
    maps: Path | None = None
    maps_png: int = 8
    maps_vmax: float = 0.0
    threshold_from: Path | None = None
    threshold_split: tuple[str, str] | None = None
    tpr: float = 0.95
    options: dict = dataclasses.field(default_factory=dict)
    device: str = "cpu"
    batch_size: int = 16
    seed: int = 0

    def __post_init__(self):
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size: expected >= 1, got {self.batch_size}")
        if self.maps_png < 0:
            raise ConfigError(f"--maps-png: expected >= 0, got {self.maps_png}")
        if self.maps_vmax < 0:
            raise ConfigError(f"--maps-vmax: expected >= 0 (0 = per-run 99th percentile), got {self.maps_vmax}")
        if not 0.0 < self.tpr <= 1.0:
            raise ConfigError(f"--tpr: expected (0, 1], got {self.tpr}")


# --- uav scale / uav eval -----------------------------------------------------------------

UAV_DEPTH_SOURCES = ("oracle", "mde")
UAV_POSITIONS = ("gt", "gps")
UAV_ATTITUDES = ("gt", "imu")
UAV_SMOOTHERS = ("none", "median", "ema")
UAV_DISP_MODES = ("monodepth2", "inverse")
UAV_EVAL_MODES = ("raw", "smooth", "sequence", "gt_median")
# Ground-truth depth caps for `uav eval` per dataset (the seed evaluates Mid-Air on 0-500 m).
UAV_MAX_DEPTH_M = {"midair": 500.0, "kitti": 80.0}
UAV_CROP = {"kitti": "garg"}


def _choice(value, choices, option: str) -> None:
    if value not in choices:
        raise ConfigError(f"{option}: expected one of {', '.join(choices)}, got {value!r}")


@dataclass(frozen=True)
class UAVScaleConfig:
    """`dsdtool uav scale`: per-frame metric scale of relative depth from navigation data."""

    dataset: str
    root: Path
    out: Path
    split: str | None = None
    dataset_options: tuple[tuple[str, object], ...] = ()  # loader options (-o KEY=VALUE), typed
    depth: str = "oracle"  # oracle = ground truth / oracle_scale (isolates the scale step); mde
    mde: Path | None = None
    oracle_scale: float = 10.0
    disp_mode: str = "monodepth2"  # monodepth2: disp_to_depth(0.1, 100); inverse: 1 / disp
    position: str = "gt"
    attitude: str = "gt"
    use_attitude: bool = True  # False: the seed's ablation, no rotation between frames
    matcher: str = "sift"
    n_features: int = 1000
    ratio: float = 0.8
    ransac: str = "essential"
    ransac_px: float = 1.0
    interval: int = 1
    estimator: str = "projected"
    weighting: str = "inverse_depth"
    outlier_k: float = 3.0
    min_matches: int = 15
    min_baseline_m: float = 0.05
    smooth: str = "none"
    smooth_window: int = 5
    smooth_alpha: float = 0.3
    width: int | None = None  # working resolution (default: the dataset's image size)
    height: int | None = None
    limit: int | None = None
    threads: int | None = None  # OpenCV threads (None: OpenCV's default)
    device: str = "cpu"
    seed: int = 0
    quiet: bool = False

    def __post_init__(self):
        from dsdtool.uav.geometry import ESTIMATORS, WEIGHTINGS
        from dsdtool.uav.matching import MATCHERS, RANSAC_MODELS

        _choice(self.depth, UAV_DEPTH_SOURCES, "--depth")
        _choice(self.position, UAV_POSITIONS, "--position")
        _choice(self.attitude, UAV_ATTITUDES, "--attitude")
        _choice(self.matcher, MATCHERS, "--matcher")
        _choice(self.ransac, RANSAC_MODELS, "--ransac")
        _choice(self.estimator, ESTIMATORS, "--estimator")
        _choice(self.weighting, WEIGHTINGS, "--weighting")
        _choice(self.smooth, UAV_SMOOTHERS, "--smooth")
        _choice(self.disp_mode, UAV_DISP_MODES, "--disp-mode")
        if self.depth == "mde" and self.mde is None:
            raise ConfigError("--mde: --depth mde needs --mde PATH (a Monodepth2 folder or dsdtool checkpoint)")
        if self.depth == "oracle" and self.mde is not None:
            raise ConfigError("--mde: given with --depth oracle; pass --depth mde to use the network")
        if not (self.oracle_scale > 0 and self.oracle_scale < float("inf")):
            raise ConfigError(f"--oracle-scale: expected a positive number, got {self.oracle_scale}")
        if self.interval < 1:
            raise ConfigError(f"--interval: expected a frame gap >= 1, got {self.interval}")
        if self.n_features < 8:
            raise ConfigError(f"--n-features: expected >= 8 keypoints per image, got {self.n_features}")
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"--ratio: expected a Lowe ratio in (0, 1], got {self.ratio}")
        if not self.ransac_px > 0:
            raise ConfigError(f"--ransac-px: expected a positive threshold in pixels, got {self.ransac_px}")
        if not self.outlier_k > 0:
            raise ConfigError(f"--outlier-k: expected a positive number of robust sigmas, got {self.outlier_k}")
        if self.min_matches < 5:
            raise ConfigError(f"--min-matches: expected >= 5 (the essential-matrix minimum), got {self.min_matches}")
        if not self.min_baseline_m >= 0:
            raise ConfigError(f"--min-baseline-m: expected metres >= 0, got {self.min_baseline_m}")
        if self.smooth_window < 1:
            raise ConfigError(f"--smooth-window: expected >= 1 frames, got {self.smooth_window}")
        if not 0 < self.smooth_alpha <= 1:
            raise ConfigError(f"--smooth-alpha: expected an EMA weight in (0, 1], got {self.smooth_alpha}")
        if (self.width is None) != (self.height is None):
            raise ConfigError("--width/--height: give both (the working resolution) or neither")
        if self.width is not None and (self.width < 16 or self.height < 16):
            raise ConfigError(f"--width/--height: expected at least 16 px, got {self.width}x{self.height}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit: expected a number of frames >= 1, got {self.limit}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads: expected >= 1, got {self.threads}")


@dataclass(frozen=True)
class UAVEvalConfig:
    """`dsdtool uav eval`: absolute-depth metrics and timing of one or more `uav scale` runs."""

    scales: tuple[Path, ...]
    out: Path
    root: Path | None = None  # override the dataset root recorded in the run's config.json
    modes: tuple[str, ...] = ()  # () = raw, sequence, gt_median, and smooth where the run smoothed
    min_depth: float = 1e-3
    max_depth: float | None = None  # None = UAV_MAX_DEPTH_M of the dataset
    crop: str | None = "auto"  # auto = UAV_CROP of the dataset (garg for KITTI), else none
    device: str = "cpu"
    quiet: bool = False

    def __post_init__(self):
        if not self.scales:
            raise ConfigError("--scales: give at least one `uav scale` output folder or its frames.csv")
        for m in self.modes:
            _choice(m, UAV_EVAL_MODES, "--modes")
        if self.max_depth is not None and not self.max_depth > self.min_depth:
            raise ConfigError(f"--max-depth: expected more than --min-depth {self.min_depth}, got {self.max_depth}")
        if not self.min_depth >= 0:
            raise ConfigError(f"--min-depth: expected metres >= 0, got {self.min_depth}")
        if self.crop not in ("auto", None, "garg", "eigen"):
            raise ConfigError(f"--crop: expected auto, none, garg or eigen, got {self.crop!r}")


# --- depth network and feature cache: train-mde, extract, eval depth ----------------------

MDE_SUPERVISIONS = ("depth", "stereo")
MDE_DEPTH_LOSSES = ("silog", "berhu", "l1_log")
MDE_SCHEDULES = ("onecycle", "step", "constant")
EXTRACT_LAYERS = ("X0", "stem", "X1", "X2", "X3", "X4")
EXTRACT_DTYPES = ("float16", "float32")
DEPTH_SCALINGS = ("median", "none", "stereo")
DEPTH_GT_SOURCES = ("cache", "native")


def parse_extract_layers(text: str, field: str = "--layers") -> tuple[str, ...]:
    """``0,1,2,3,4`` / ``X0,X3`` / ``stem`` / ``all`` -> layer names in cache order (X0, stem, X1..X4)."""
    text = str(text).strip()
    if text.lower() == "all":
        return EXTRACT_LAYERS
    out = set()
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name = "stem" if part.lower() == "stem" else part.upper() if part.upper().startswith("X") else f"X{part}"
        if name not in EXTRACT_LAYERS:
            raise ConfigError(f"{field}: expected a comma list of 0..4, X0..X4, stem, or 'all', got {part!r}")
        out.add(name)
    if not out:
        raise ConfigError(f"{field}: expected a comma list of 0..4, X0..X4, stem, or 'all', got {text!r}")
    return tuple(n for n in EXTRACT_LAYERS if n in out)


def parse_shard(text: str | None, field: str = "--shard") -> tuple[int, int] | None:
    """``K/N`` (1-based) -> (K, N); None stays None."""
    if text is None:
        return None
    try:
        k, n = (int(p) for p in str(text).split("/"))
    except ValueError:
        raise ConfigError(f"{field}: expected K/N such as 2/4 (shard K of N, 1-based), got {text!r}") from None
    if not 1 <= k <= n:
        raise ConfigError(f"{field}: expected 1 <= K <= N, got {text!r}")
    return k, n


@dataclass(frozen=True)
class TrainMDEConfig:
    """`dsdtool train-mde`: the Monodepth2 architecture (ResNet encoder + depth decoder).

    supervision "depth": ``depth_loss`` against depth_m where valid (silog: Eigen's
    scale-invariant log loss with variance weight ``silog_lambda``, x10 as in BTS/AdaBins;
    berhu; l1_log: L1 on log depth), every decoder scale upsampled to full resolution.
    supervision "stereo": Monodepth2's photometric loss between the left image and the right
    image warped by the predicted depth (SSIM 0.85 + L1 0.15, per-pixel auto-masking,
    edge-aware smoothness ``smoothness`` / 2**scale, all scales at full resolution), using the
    true ``baseline_m`` and K, so the model is metric (evaluate with --scaling none).
    Defaults: Adam, ``lr`` with a one-cycle schedule (``step``: Monodepth2's x0.1 at 3/4 of the
    epochs), Monodepth2's augmentation (flip, colour jitter, p=0.5 each).
    """

    dataset: str
    root: Path
    out: Path
    split: str | None = None
    val_split: str | None = None
    supervision: str = "depth"
    depth_loss: str = "silog"
    silog_lambda: float = 0.85
    epochs: int = 20
    lr: float = 1e-4
    schedule: str = "onecycle"
    warmup: float = 0.3  # one-cycle: fraction of the steps spent rising to lr
    weight_decay: float = 0.0
    height: int = 192
    width: int = 640
    batch_size: int = 12
    num_layers: int = 18
    scales: int = 4
    smoothness: float = 1e-3
    ssim_weight: float = 0.85
    automask: bool = True
    augment: bool = True
    min_depth: float = 0.1
    max_depth: float = 100.0
    max_samples: int | None = None
    crop_width: int | None = None  # train on random full-height crops this wide (multiple of 32)
    dataset_options: tuple[tuple[str, object], ...] = ()  # loader options (-o KEY=VALUE), typed
    device: str = "cpu"
    seed: int = 0
    workers: int = 0

    def __post_init__(self):
        if self.supervision not in MDE_SUPERVISIONS:
            raise ConfigError(f"--supervision: expected one of {', '.join(MDE_SUPERVISIONS)}, got {self.supervision!r}")
        if self.depth_loss not in MDE_DEPTH_LOSSES:
            raise ConfigError(f"--depth-loss: expected one of {', '.join(MDE_DEPTH_LOSSES)}, got {self.depth_loss!r}")
        if self.schedule not in MDE_SCHEDULES:
            raise ConfigError(f"--schedule: expected one of {', '.join(MDE_SCHEDULES)}, got {self.schedule!r}")
        if self.height < 64 or self.width < 64 or self.height % 32 or self.width % 32:
            raise ConfigError(f"--height/--width: expected multiples of 32, at least 64 (5 stride-2 stages, then a reflection pad), got {self.height}x{self.width}")
        if self.num_layers not in (18, 34, 50):
            raise ConfigError(f"--num-layers: expected 18, 34 or 50, got {self.num_layers}")
        if not 1 <= self.scales <= 4:
            raise ConfigError(f"--scales: expected 1..4, got {self.scales}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')}: expected >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ConfigError(f"--lr: expected > 0, got {self.lr}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0, got {self.workers}")
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(f"--min-depth/--max-depth: need 0 < min < max, got {self.min_depth}, {self.max_depth}")
        if self.max_samples is not None and self.max_samples < 1:
            raise ConfigError(f"--max-samples: expected >= 1, got {self.max_samples}")
        if not 0.0 < self.warmup < 1.0:
            raise ConfigError(f"--warmup: expected a fraction of the steps in (0, 1), got {self.warmup}")
        if self.crop_width is not None and (self.crop_width < 64 or self.crop_width % 32 or self.crop_width > self.width):
            raise ConfigError(f"--crop-width: expected a multiple of 32 in [64, --width={self.width}], got {self.crop_width}")


@dataclass(frozen=True)
class ExtractConfig:
    """`dsdtool extract`: run the MDE over a split and cache the chosen layers to HDF5."""

    dataset: str
    root: Path
    out: Path
    mde: Path | None = None
    split: str | None = None
    layers: tuple[str, ...] = ("X0", "X1", "X2", "X3", "X4")
    dtype: str = "float16"
    batch_size: int = 8
    workers: int = 0
    device: str = "cpu"
    shard: tuple[int, int] | None = None
    merge: bool = False
    overwrite: bool = False
    dataset_options: tuple[tuple[str, object], ...] = ()  # loader options (-o KEY=VALUE), typed

    def __post_init__(self):
        bad = [x for x in self.layers if x not in EXTRACT_LAYERS]
        if bad or not self.layers:
            raise ConfigError(f"--layers: expected names among {', '.join(EXTRACT_LAYERS)}, got {list(self.layers)}")
        if self.dtype not in EXTRACT_DTYPES:
            raise ConfigError(f"--dtype: expected one of {', '.join(EXTRACT_DTYPES)}, got {self.dtype!r}")
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size: expected >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0, got {self.workers}")
        if self.merge and self.shard is not None:
            raise ConfigError("--merge and --shard: merge joins finished shards; run it without --shard")
        if self.mde is None and not self.merge:
            raise ConfigError("--mde: required; pass a Monodepth2 weights folder (encoder.pth + depth.pth) or a `dsdtool train-mde` output")


@dataclass(frozen=True)
class EvalDepthConfig:
    """`dsdtool eval depth`: Monodepth2's depth metrics of a cached prediction.

    scaling: "median" (per-image median ratio, monocular models), "none" (metric models),
    "stereo" (x5.4, Monodepth2 stereo-trained weights) or a fixed factor. gt: "cache" (the
    cached ground truth at the model resolution) or "native" (re-read from the dataset at
    ``gt_root`` at its own resolution, the disparity resized to it as Monodepth2 does).
    """

    cache: Path
    out: Path | None = None
    scaling: str = "median"
    factor: float = 1.0
    crop: str | None = None
    min_depth: float = 1e-3
    max_depth: float = 80.0
    gt: str = "cache"
    gt_root: Path | None = None
    dataset_options: tuple[tuple[str, object], ...] = ()  # with gt native: overrides the cached ones

    def __post_init__(self):
        if self.scaling not in (*DEPTH_SCALINGS, "factor"):
            raise ConfigError(f"--scaling: expected median, none, stereo or a number, got {self.scaling!r}")
        if not self.factor > 0:
            raise ConfigError(f"--scaling: a fixed factor must be > 0, got {self.factor}")
        if self.crop not in (None, "garg", "eigen"):
            raise ConfigError(f"--crop: expected garg or eigen, got {self.crop!r}")
        if not 0 <= self.min_depth < self.max_depth:
            raise ConfigError(f"--min-depth/--max-depth: need 0 <= min < max, got {self.min_depth}, {self.max_depth}")
        if self.gt not in DEPTH_GT_SOURCES:
            raise ConfigError(f"--gt: expected one of {', '.join(DEPTH_GT_SOURCES)}, got {self.gt!r}")
        if self.gt == "native" and self.gt_root is None:
            raise ConfigError("--gt native needs --gt-root DIR (the dataset root the cache was extracted from)")


# --- datasets inspect ---------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetsInspectConfig:
    """`dsdtool datasets inspect`: counts, resolution, ground truth present, what is missing.

    options: dataset-specific loader options (``open_dataset(name, root, split, **options)``),
    already typed. samples: how many samples to read (evenly spaced); 0 reads every sample.
    """

    name: str
    root: Path
    split: str | None = None
    options: dict = dataclasses.field(default_factory=dict)
    samples: int = 3

    def __post_init__(self):
        if self.samples < 0:
            raise ConfigError(f"--samples: expected >= 0 (0 = all), got {self.samples}")


# --- stereo ---------------------------------------------------------------------------------

STEREO_CALIB_FORMATS = ("kitti", "kitti2015", "cityscapes")
STEREO_CONVENTIONS = ("opencv", "opengl")
STEREO_VOXEL_FORMATS = ("centers", "open3d", "both")
STEREO_FILL_MODES = ("none", "background")
STEREO_GT = ("occ", "noc")


def _check_stereo_common(matcher: str, max_disp: int, fill: str, device: str) -> None:
    if matcher not in ("sgbm", "msnet2d"):
        raise ConfigError(f"--matcher: expected sgbm or msnet2d, got {matcher!r}")
    if max_disp < 16:
        raise ConfigError(f"--max-disp: expected at least 16 px, got {max_disp}")
    if fill not in STEREO_FILL_MODES:
        raise ConfigError(f"--fill: expected one of {', '.join(STEREO_FILL_MODES)}, got {fill!r}")
    if not (device == "cpu" or device.startswith("cuda")):
        raise ConfigError(f"--device: expected cpu or cuda[:N], got {device!r}")


@dataclass(frozen=True)
class StereoConfig:
    """`dsdtool stereo`: one rectified pair -> disparity, depth, PLY cloud, voxel grid, density.

    The pair is ``left``/``right`` image files with a calibration (``calib`` file of
    ``calib_format``, or explicit ``fx``/``cx``/``cy``/``baseline_m``), or sample ``index`` of
    ``dataset`` at ``root`` (K and baseline from the dataset). ``voxel_size_m`` 0 and
    ``density`` False skip those steps; ``density_radius_m`` None = CloudCompare's default.
    """

    out: Path
    left: Path | None = None
    right: Path | None = None
    calib: Path | None = None
    calib_format: str = "kitti"
    cameras: str = "color"
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    baseline_m: float | None = None
    dataset: str | None = None
    root: Path | None = None
    split: str | None = None
    index: int = 0
    matcher: str = "sgbm"
    preset: str = "kitti"
    weights: Path | None = None
    max_disp: int = 192
    lr_check: bool = False
    fill: str = "none"
    max_depth_m: float | None = 80.0
    convention: str = "opencv"
    ply_ascii: bool = False
    voxel_size_m: float = 0.05
    voxel_format: str = "centers"
    density: bool = True
    density_radius_m: float | None = None
    device: str = "cpu"
    quiet: bool = False

    def __post_init__(self):
        _check_stereo_common(self.matcher, self.max_disp, self.fill, self.device)
        from_files = self.left is not None or self.right is not None
        if from_files and self.dataset is not None:
            raise ConfigError("give either --left/--right (with a calibration) or --dataset/--root/--index, not both")
        if not from_files and self.dataset is None:
            raise ConfigError("no input pair: pass --left L.png --right R.png with --calib (or --fx --cx --cy "
                              "--baseline), or --dataset NAME --root DIR --index I")
        if from_files:
            if self.left is None or self.right is None:
                raise ConfigError("--left and --right go together: pass both images of the rectified pair")
            explicit = [self.fx, self.cx, self.cy, self.baseline_m]
            if self.calib is None and any(v is None for v in explicit):
                missing = [n for n, v in zip(("--fx", "--cx", "--cy", "--baseline"), explicit, strict=True) if v is None]
                raise ConfigError(f"no calibration: pass --calib FILE --calib-format {'|'.join(STEREO_CALIB_FORMATS)}, "
                                  f"or explicit --fx --cx --cy --baseline (missing {' '.join(missing)})")
            if self.calib is not None and any(v is not None for v in explicit):
                raise ConfigError("give either --calib or explicit --fx/--cx/--cy/--baseline, not both")
        elif self.root is None:
            raise ConfigError("--dataset needs --root DIR (the dataset folder)")
        if self.calib_format not in STEREO_CALIB_FORMATS:
            raise ConfigError(f"--calib-format: expected one of {', '.join(STEREO_CALIB_FORMATS)}, got {self.calib_format!r}")
        if self.cameras not in ("color", "gray"):
            raise ConfigError(f"--cameras: expected color or gray, got {self.cameras!r}")
        if self.matcher == "msnet2d" and self.weights is None:
            raise ConfigError("--matcher msnet2d needs --weights PATH (a released MobileStereoNet MSNet2D checkpoint)")
        if self.max_depth_m is not None and not self.max_depth_m > 0:
            raise ConfigError(f"--max-depth: expected a positive number of metres (or 0 for no cut), got {self.max_depth_m}")
        if self.convention not in STEREO_CONVENTIONS:
            raise ConfigError(f"--convention: expected one of {', '.join(STEREO_CONVENTIONS)}, got {self.convention!r}")
        if self.voxel_size_m < 0:
            raise ConfigError(f"--voxel-size: expected >= 0 m (0 = no voxel grid), got {self.voxel_size_m}")
        if self.voxel_format not in STEREO_VOXEL_FORMATS:
            raise ConfigError(f"--voxel-format: expected one of {', '.join(STEREO_VOXEL_FORMATS)}, got {self.voxel_format!r}")
        if self.density_radius_m is not None and not self.density_radius_m > 0:
            raise ConfigError(f"--density-radius: expected a positive number of metres, got {self.density_radius_m}")
        if self.index < 0:
            raise ConfigError(f"--index: expected >= 0, got {self.index}")


@dataclass(frozen=True)
class EvalStereoConfig:
    """`dsdtool eval stereo`: EPE, D1 (all/bg/fg), Thres1-3 and run time of a matcher on a dataset.

    gt: ``occ`` (disp_occ_0, all pixels with ground truth: the KITTI ranking) or ``noc``.
    fill: ``background`` interpolates missing estimates as the KITTI devkit does before
    scoring (and reports the density of valid estimates); ``none`` scores holes as 0.
    max_gt_disp: exclude gt >= this (GwcNet/MobileStereoNet evaluate gt < 192); None = devkit.
    """

    dataset: str
    root: Path
    out: Path
    split: str | None = None
    matcher: str = "sgbm"
    preset: str = "kitti"
    weights: Path | None = None
    max_disp: int = 192
    lr_check: bool = False
    gt: str = "occ"
    fill: str = "background"
    max_gt_disp: float | None = None
    limit: int | None = None
    save_disp: bool = False
    device: str = "cpu"
    quiet: bool = False

    def __post_init__(self):
        _check_stereo_common(self.matcher, self.max_disp, self.fill, self.device)
        if self.gt not in STEREO_GT:
            raise ConfigError(f"--gt: expected occ or noc, got {self.gt!r}")
        if self.matcher == "msnet2d" and self.weights is None:
            raise ConfigError("--matcher msnet2d needs --weights PATH (a released MobileStereoNet MSNet2D checkpoint)")
        if self.max_gt_disp is not None and not self.max_gt_disp > 0:
            raise ConfigError(f"--max-gt-disp: expected a positive number of px, got {self.max_gt_disp}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit: expected >= 1, got {self.limit}")


# --- datasets synth -------------------------------------------------------------------------

SYNTH_WORLDS = ("driving", "drone")
SYNTH_FORMATS = ("kitti", "kitti2015", "cityscapes", "ddad", "midair")


@dataclass(frozen=True)
class SynthConfig:
    """`dsdtool datasets synth`: the synthetic world written in a real dataset format.

    frames: rendered training frames (val_frames / test_frames default to frames // 10 and
    frames // 5, at least 1); every test frame is rendered once per condition (paired splits).
    seq_frames: frames per drive / snippet / flight. height, width: None = the format's default
    (kitti, kitti2015 96x320; cityscapes 128x256; ddad 128x204; midair 128x128).
    conditions: test conditions besides clear (clear, fog, rain, night, dusk, noise, blur,
    domain; NAME:SEVERITY, fog_bBETA); fog_betas adds one fog split per beta (1/m).
    rig: camera rig (kitti, cityscapes, ddad, domain); None = the format's own.
    stereo: also render the right view; lidar: write LiDAR scans (kitti, ddad).
    """

    out: Path
    world: str = "driving"
    fmt: str = "kitti"
    frames: int = 200
    val_frames: int | None = None
    test_frames: int | None = None
    seq_frames: int = 50
    height: int | None = None
    width: int | None = None
    conditions: tuple[str, ...] = ("clear", "fog", "night", "rain", "domain")
    fog_betas: tuple[float, ...] = ()
    rig: str | None = None
    stereo: bool = True
    lidar: bool = True
    seed: int = 0
    workers: int = 1
    quiet: bool = False

    def __post_init__(self):
        if self.world not in SYNTH_WORLDS:
            raise ConfigError(f"--world: expected one of {', '.join(SYNTH_WORLDS)}, got {self.world!r}")
        if self.fmt not in SYNTH_FORMATS:
            raise ConfigError(f"--format: expected one of {', '.join(SYNTH_FORMATS)}, got {self.fmt!r}")
        if self.frames < 0:
            raise ConfigError(f"--frames: expected >= 0, got {self.frames}")
        if self.seq_frames < 1:
            raise ConfigError(f"--seq-frames: expected >= 1, got {self.seq_frames}")
        if self.workers < 1:
            raise ConfigError(f"--workers: expected >= 1, got {self.workers}")


# --- datasets corrupt ---------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetsCorruptConfig:
    """`dsdtool datasets corrupt`: corrupted copies of a dataset (ImageNet-C / KITTI-C families).

    corruptions / severities: resolved names and levels (1..5); one pair writes ``out`` itself,
    several write ``out/<corruption>/s<k>/``. options: typed loader options. fog_model: auto
    (depth fog where ground truth exists), depth, or image (plasma fog). link: how the dataset
    tree is mirrored (hard links falling back to copies, symlinks, or copies). workers: 0 =
    corrupt in this process.
    """

    name: str
    root: Path
    out: Path
    corruptions: tuple[str, ...]
    severities: tuple[int, ...]
    split: str | None = None
    seed: int = 0
    options: dict = dataclasses.field(default_factory=dict)
    fog_model: str = "auto"
    link: str = "hard"
    jpeg_quality: int = 95
    workers: int = 0

    def __post_init__(self):
        from dsdtool.data.corrupt import FOG_MODELS, LINK_MODES, check_corruption, check_severity

        if not self.corruptions:
            raise ConfigError("--corruption: expected at least one corruption (or all)")
        for c in self.corruptions:
            check_corruption(c)
        if not self.severities:
            raise ConfigError("--severity: expected at least one of 1..5 (or all)")
        for s in self.severities:
            check_severity(s)
        if self.fog_model not in FOG_MODELS:
            raise ConfigError(f"--fog-model: expected one of {', '.join(FOG_MODELS)}, got {self.fog_model!r}")
        if self.link not in LINK_MODES:
            raise ConfigError(f"--link: expected one of {', '.join(LINK_MODES)}, got {self.link!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality: expected 1..100, got {self.jpeg_quality}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0 (0 = in this process), got {self.workers}")
        if self.seed < 0:
            raise ConfigError(f"--seed: expected >= 0, got {self.seed}")


# --- wider benchmark detectors: imgdec, post, drop, log -------------------------------------

WIDER_AGGREGATIONS = ("mean", "minmax-mean")
STEM_SOURCES = ("auto", "cache", "image")
DECODER_INITS = ("random", "mde")
LOG_TARGETS = ("disp", "gt_depth")


def _check_decoder_common(cfg) -> None:
    """Checks shared by the decoders trained on frozen encoder features (imgdec, drop, log)."""
    _positive(cfg, "epochs", "batch_size", "lr", "step_epochs", "gamma")
    if not cfg.scales or any(s not in (0, 1, 2, 3) for s in cfg.scales) or len(set(cfg.scales)) != len(cfg.scales):
        raise ConfigError(f"scales: expected distinct values of 0, 1, 2, 3, got {list(cfg.scales)}")
    if 0 not in cfg.scales:
        raise ConfigError(f"scales: must include 0 (the full-resolution output is what is scored), got {list(cfg.scales)}")
    if cfg.stem not in STEM_SOURCES:
        raise ConfigError(f"stem: expected one of {', '.join(STEM_SOURCES)}, got {cfg.stem!r}")
    _check_aggregations(cfg)


def _check_aggregations(cfg) -> None:
    bad = [a for a in cfg.aggregations if a not in WIDER_AGGREGATIONS]
    if bad or not cfg.aggregations:
        raise ConfigError(f"aggregations: expected some of {', '.join(WIDER_AGGREGATIONS)}, got {list(cfg.aggregations)}")


@dataclass(frozen=True)
class ImgDecConfig:
    """Image decoder (Hornauer et al., ICCV 2023): reconstruct the input from frozen features.

    A Monodepth2-shaped decoder with a 3-channel sigmoid head per scale, fed the frozen
    encoder's stem and X1..X4, trained with the L1 to X0 (each scale upsampled to full size, as
    Monodepth2 does its losses). Optimiser as Monodepth2 (the paper's weights_19 = 20 epochs):
    Adam 1e-4, batch 12, step x0.1 after 15. Score: per pixel max over RGB of |I - I^|;
    ``mean`` over the image, ``minmax-mean`` = mean after min-max normalising each map (the
    reference). ``stem``: the H/2 skip from the cache (``cache``), recomputed from X0 with
    the MDE's conv1/bn1 (``image``; needs ``mde`` or the cache's model path), or ``auto``.
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        _check_decoder_common(self)


@dataclass(frozen=True)
class PostConfig:
    """Post-processing disagreement (Godard et al. 2017): |d(x) - flip(d(flip(x)))| per pixel.

    Needs the MDE that made the caches: ``mde`` (a Monodepth2 weights folder) or, empty, the
    path the cache records in its ``model`` attribute. Sigmoid-disparity units; aggregated by
    ``mean`` (the reference) and optionally ``minmax-mean``.
    """

    mde: str = ""
    aggregations: tuple[str, ...] = ("mean",)

    def __post_init__(self):
        _check_aggregations(self)


@dataclass(frozen=True)
class DropConfig:
    """MC dropout (Gal & Ghahramani 2016) on a Monodepth2 decoder over frozen encoder features.

    A DepthDecoder with Dropout2d(p) after every upconv (mono-uncertainty's Drop, p = 0.2),
    trained with the L1 to the cached disparity at each scale in ``scales`` (upsampled); score =
    per-pixel variance (unbiased) of the scale-0 disparity over ``passes`` stochastic passes
    (reference 8), aggregated by ``mean`` and ``minmax-mean`` (the reference normalises each
    map). ``init``: ``random`` or ``mde`` (start from the MDE's own depth.pth).
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    p: float = 0.2
    passes: int = 8
    init: str = "random"
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        _check_decoder_common(self)
        if not 0.0 < self.p < 1.0:
            raise ConfigError(f"p: expected a dropout probability in (0, 1), got {self.p}")
        if self.passes < 2:
            raise ConfigError(f"passes: a variance needs at least 2 stochastic passes, got {self.passes}")
        if self.init not in DECODER_INITS:
            raise ConfigError(f"init: expected one of {', '.join(DECODER_INITS)}, got {self.init!r}")


@dataclass(frozen=True)
class LogConfig:
    """Log-likelihood uncertainty (Poggi et al. 2020 'Log', Kendall & Gal 2017).

    A Monodepth2 decoder over the frozen encoder features with two heads per scale, mu
    (sigmoid disparity) and log b; loss |mu - target| / b + log b (Laplacian NLL) at each scale
    in ``scales`` (upsampled). ``target``: ``disp`` (the cached MDE disparity, the self-teaching
    signal; default) or ``gt_depth`` (ground truth converted to sigmoid disparity with the MDE's
    depth range, valid pixels only). Score: b = exp(log b) at scale 0, ``mean`` and
    ``minmax-mean`` (the reference).
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    target: str = "disp"
    init: str = "random"
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        _check_decoder_common(self)
        if self.target not in LOG_TARGETS:
            raise ConfigError(f"target: expected one of {', '.join(LOG_TARGETS)}, got {self.target!r}")
        if self.init not in DECODER_INITS:
            raise ConfigError(f"init: expected one of {', '.join(DECODER_INITS)}, got {self.init!r}")


# --- demo ----------------------------------------------------------------------------------

DEMO_WORLDS = ("driving", "drone")
DEMO_SIZES = ("tiny", "small", "paper")
DEMO_DETECTORS = ("i2i", "vae", "lr", "ssd", "ts")  # the seed's Table S2 set


@dataclass(frozen=True)
class DemoConfig:
    """`dsdtool demo`: the whole DSD evaluation on the built-in synthetic data.

    size: ``small`` (default; 320x96 driving / 128x128 drone, CPU budget <= 10 min on 2 cores),
    ``paper`` (640x192 and the seed's epochs, for a machine with a GPU), ``tiny`` (seconds; the
    test suite's smoke run). The per-size numbers live in ``dsdtool.demo.PRESETS``.
    detectors: which detectors to run; the default is the seed's comparison (i2i and the four
    baselines of Table S2), ``imgdec``, ``post``, ``drop`` and ``log`` can be added (each costs
    minutes of CPU at size small). layers: the I2I inputs.
    """

    out: Path = Path("demo_out")
    world: str = "driving"
    size: str = "small"
    detectors: tuple[str, ...] = DEMO_DETECTORS
    layers: tuple[str, ...] = ("X0", "X1", "X2", "X3", "X4")
    table_layer: int = 3
    device: str = "cpu"
    seed: int = 0
    workers: int = 2

    def __post_init__(self):
        if self.world not in DEMO_WORLDS:
            raise ConfigError(f"--world: expected one of {', '.join(DEMO_WORLDS)}, got {self.world!r}")
        if self.size not in DEMO_SIZES:
            raise ConfigError(f"--size: expected one of {', '.join(DEMO_SIZES)}, got {self.size!r}")
        if not self.detectors:
            raise ConfigError("--detectors: give at least one detector")
        from dsdtool.detectors.base import DETECTORS

        unknown = [d for d in self.detectors if d not in DETECTORS]
        if unknown:
            raise ConfigError(f"--detectors: unknown detector(s) {', '.join(map(repr, unknown))}; choose from {', '.join(DETECTORS)}")
        if len(set(self.detectors)) != len(self.detectors):
            raise ConfigError(f"--detectors: a detector is named twice in {','.join(self.detectors)}")
        bad = [x for x in self.layers if x not in LAYER_NAMES]
        if bad or not self.layers:
            raise ConfigError(f"layers: expected some of {', '.join(LAYER_NAMES)}, got {list(self.layers)}")
        if not 0 <= self.table_layer <= 4:
            raise ConfigError(f"--layer: expected 0..4, got {self.table_layer}")
        if self.workers < 1:
            raise ConfigError(f"--workers: expected >= 1, got {self.workers}")
