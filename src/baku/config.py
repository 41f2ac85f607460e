"""Typed configuration: dataclasses, named presets from the paper's hyperparameter table, dotted overrides.

``baku train metaworld data.path=/data/mw train.steps=2000 model.head=gmm``: the first word
is a preset, every ``key=value`` after it overrides one field. Unknown keys and values of
the wrong type are rejected with a message naming them. Every run writes the resolved
config (``config.json``) and every checkpoint carries it.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal


class ConfigError(ValueError):
    """A config key or value is invalid; the message names it."""


@dataclass
class DataConfig:
    path: str = ""
    """Dataset folder (a ``baku`` episode store)."""
    history: int = 1
    """Observation history length h (paper: 1, i.e. no history)."""
    chunk: int = 10
    """Action chunk length q predicted per step (paper: 10 LIBERO/Meta-World, 3 DMC, 20 xArm)."""
    balance: Literal["task", "frame"] = "task"
    """Sample a task uniformly, then an episode, then a step (paper) or sample frames uniformly."""
    val_fraction: float = 0.0
    """Fraction of each task's episodes held out for a validation loss (0 = none: every demonstration
    is trained on, as the authors' code; at least one episode per task is always trained on)."""
    val_episodes: list[int] = field(default_factory=list)
    """Episodes held out for a validation loss, by their index in the dataset (``episodes/000042`` is 42;
    what errors and ``baku info`` call "episode 42"), e.g. ``data.val_episodes=3,17,42``; never trained on."""
    max_episodes_per_task: int = 0
    """Use at most this many episodes per task (0 = all; paper: 35 Meta-World, 50 LIBERO)."""
    cameras: list[str] = field(default_factory=list)
    """Camera names to use, in token order (empty = every camera in the dataset)."""
    obs: Literal["pixels", "state"] = "pixels"
    """Observation type: camera images (+ proprio) or the low-dimensional ``state`` vector (DMC)."""
    use_proprio: bool = True
    """Add a proprioception token when the dataset has ``proprio``."""
    action_norm: Literal["minmax", "meanstd", "identity"] = "minmax"
    """Action normalization: min/max to [-1, 1] (matches the tanh MLP head), mean/std, or none. The
    reference uses none for LIBERO, Meta-World and DMC (their actions already lie in [-1, 1]) and min/max
    to [0, 1] for xArm; min/max works for any robot's action range (README, "differs on purpose":
    identity for actions and state gave 0.31 against 0.82 on MT10 state)."""
    lowdim_norm: Literal["minmax", "meanstd", "identity"] = "meanstd"
    """Normalization of proprio/state inputs (the reference: none for LIBERO, Meta-World, DMC; min/max for
    xArm). Mean/std puts every state dimension on one scale, whatever its units."""
    num_workers: int = 0
    """Data-loading worker processes; 0 = one prefetch thread in the trainer (best on 2 cores)."""
    prefetch: int = 4
    """Batches prepared ahead of the training step."""
    goal_k: int = 30
    """Intermediate-goal offset: the goal is the frame k steps ahead in the same demo (paper: 30 MW, 50 LIBERO)."""
    goal_jitter: int = 30
    """Intermediate goals in training: k + d steps ahead, d uniform in [-goal_jitter, goal_jitter), as the
    reference (30 LIBERO / Meta-World, 9 xArm); evaluation uses k exactly. 0 = always k."""
    augment: Literal["none", "shift"] = "none"
    """Training-time image augmentation (``baku.data.augment``): ``shift`` pads each image by
    ``augment_pad`` pixels (edge) and crops back at a random offset, the same for a sample's whole
    history (DrQ / Diffusion Policy). The paper uses none in simulation. Never applied at evaluation."""
    augment_pad: int = 4
    """Random-shift padding in pixels (DrQ: 4 at 84x84); 2 * pad must be below the image size."""


@dataclass
class ModelConfig:
    arch: Literal["baku", "rt1", "mtact"] = "baku"
    """Policy architecture: BAKU, or the paper's baselines RT-1 / MT-ACT (``baku.models.rt1`` /
    ``baku.models.mtact``; presets ``rt1-<suite>`` and ``mtact-<suite>`` set their settings; docs/baselines.md)."""
    image_size: int = 84
    """Expected square image size (paper: 84 Meta-World, 128 LIBERO/xArm); 0 = the dataset's, whatever it is
    (>= 16; the encoder ends in a spatial softmax, so one set of weights takes any size), resolved when
    training starts and recorded in config.json. The tiny preset uses 0."""
    repr_dim: int = 512
    """Width of every sensory token before the trunk."""
    hidden_dim: int = 256
    """Trunk width (paper: 256; the model-size sweep uses 128/256/512/1024)."""
    trunk: Literal["gpt", "mlp"] = "gpt"
    """Observation trunk: 'gpt' (causal transformer) or 'mlp' (tokens concatenated, 2-layer MLP)."""
    tokens: Literal["separate", "concat"] = "separate"
    """One token per camera/proprio (paper) or all of a step's sensory tokens concatenated into one."""
    history_loss: Literal["all", "last"] = "all"
    """With history h > 1: loss at every action token (multi-step, paper) or only at the last."""
    prompt: Literal["text", "goal", "intermediate_goal"] = "text"
    """Task conditioning: the instruction, the last frame of another demo of the task, or the frame
    data.goal_k steps ahead in the same demo."""
    n_layer: int = 8
    """Transformer layers."""
    n_head: int = 4
    """Attention heads."""
    dropout: float = 0.1
    """Dropout in the trunk."""
    block_size: int = 0
    """Positional-embedding table size; 0 = exactly the sequence length this config needs."""
    head: str = "mlp"
    """Action head (see ``baku.models.heads.HEADS``)."""
    head_hidden: int = 256
    """Hidden width of the action head."""
    mlp_loss: Literal["mse", "l1"] = "mse"
    """MLP head's regression loss: squared error (the reference's fixed-sigma Gaussian NLL up to scale)
    or absolute error (ACT's choice for action chunks)."""
    head_layers: int = 2
    """Hidden Linear-ReLU layers of the action heads (the reference: 2). GMM and BeT follow them with one
    more Linear(head_hidden, head_hidden) without activation, as the reference's shared trunk does."""
    encoder_width: int = 64
    """Channels of the image encoder's stem and first stage; the second has twice as many (paper and
    reference: 64, ResNet-18's), for BAKU and RT-1 (MT-ACT's own ResNet-18 backbone keeps its width). Only
    the ``tiny`` preset narrows it (16), to make a first run take seconds."""
    film: bool = True
    """FiLM-condition the image encoder on the instruction."""
    separate_encoders: bool = False
    """One image encoder per camera instead of one shared encoder."""
    language: bool = True
    """Use the instruction (prompt token + FiLM), with goal prompts too, before the goal tokens (the
    reference's use_language=true); false with model.prompt=goal|intermediate_goal = goal images alone."""
    # --- multimodal heads (baku/models/heads/*) --------------------------------------------------
    gmm_modes: int = 5
    """GMM head: mixture components."""
    gmm_min_std: float = 1e-4
    """GMM head: floor on the softplus scale."""
    gmm_inference: Literal["mode", "sample", "mean"] = "mode"
    """GMM head at inference: mean of the most likely mode, a sample, or the mixture mean (the reference)."""
    bet_bins: int = 64
    """BeT head: k-means bins over training chunks."""
    bet_kmeans_iters: int = 200
    """BeT head: at most this many k-means iterations (the reference: 200; batched, memory-bounded, stops
    early once no assignment changes)."""
    bet_offset_weight: float = 100.0
    """BeT head: weight of the offset regression loss."""
    bet_inference: Literal["sample", "argmax"] = "sample"
    """BeT / VQ-BeT heads: sample the bin (code) or take the most likely one."""
    focal_gamma: float = 2.0
    """BeT / VQ-BeT heads: focal-loss gamma."""
    vqbet_quantizers: int = 2
    """VQ-BeT: residual quantizers (paper: 2)."""
    vqbet_codes: int = 16
    """VQ-BeT: codes per quantizer (paper: 16)."""
    vqbet_latent: int = 256
    """VQ-BeT: VQ-VAE latent width (paper: 256)."""
    vqbet_vqvae_hidden: int = 128
    """VQ-BeT: VQ-VAE encoder/decoder hidden width."""
    vqbet_vqvae_steps: int = 3000
    """VQ-BeT: VQ-VAE pre-training steps (a cached stage, reused across runs and resumes). The reference
    trains 2001 epochs of batch 2048 (26k steps on MT10 x 35 demos, ~660k on LIBERO-90: hours on a CPU);
    from 3,000 to 4,000 steps the reconstruction error fell only 1.3% (README, "differs on purpose")."""
    vqbet_vqvae_batch: int = 2048
    """VQ-BeT: VQ-VAE pre-training batch."""
    vqbet_vqvae_lr: float = 1e-3
    """VQ-BeT: VQ-VAE learning rate."""
    vqbet_offset_weight: float = 100.0
    """VQ-BeT: weight of the offset loss."""
    vqbet_inference: Literal["sample", "argmax"] = "sample"
    """VQ-BeT: sample codes or take the most likely."""
    diffusion_train_steps: int = 100
    """Diffusion head: DDPM noise steps in training (paper: 100)."""
    diffusion_inference_steps: int = 10
    """Diffusion head: denoising steps at inference (DDIM; 100 with ddpm = the full chain)."""
    diffusion_sampler: Literal["ddim", "ddpm"] = "ddim"
    """Diffusion head: inference sampler."""
    diffusion_layers: int = 2
    """Diffusion head: transformer denoiser layers (paper: 2)."""
    diffusion_heads: int = 2
    """Diffusion head: denoiser attention heads."""
    diffusion_dropout: float = 0.1
    """Diffusion head: denoiser dropout."""
    diffusion_clip: float = 1.0
    """Diffusion head: clip the denoised sample to [-clip, clip] (actions are normalized to [-1, 1])."""
    # --- baselines (model.arch=rt1|mtact; docs/baselines.md) ------------------------------------
    rt1_bins: int = 256
    """RT-1: uniform bins per action dimension, between the training actions' min and max."""
    rt1_tokens: int = 8
    """RT-1: TokenLearner tokens per camera view."""
    rt1_decode: Literal["argmax", "expected"] = "argmax"
    """RT-1: decode the most likely bin (the authors) or the probability-weighted mean of the bin values."""
    mtact_dec_layers: int = 1
    """MT-ACT: transformer decoder layers (model.n_layer sets the encoder's and the CVAE encoder's)."""
    mtact_ffn: int = 3200
    """MT-ACT: feed-forward width of every transformer layer."""
    mtact_latent: int = 32
    """MT-ACT: CVAE latent width (z = 0 at inference)."""
    mtact_kl_weight: float = 10.0
    """MT-ACT: weight of the KL term beside the L1 chunk loss."""
    mtact_backbone_lr: float = 1e-4
    """MT-ACT: learning rate of the ResNet-18 backbone (every other parameter takes train.lr; the authors'
    lr_backbone=1e-4, lr=1e-5)."""


@dataclass
class TrainConfig:
    steps: int = 600_000
    """Optimizer steps."""
    time_limit_min: float = 0.0
    """Stop after this many minutes of training clock (the ``train_s`` of log.jsonl, continued across
    resumes) even if train.steps is not reached, saving a checkpoint at the step reached; 0 = off.
    ``baku demo`` sets it from its whole-command budget (--minutes). A cosine schedule still decays over
    train.steps."""
    batch_size: int = 64
    """Global batch size (split evenly across DDP ranks)."""
    lr: float = 1e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    schedule: Literal["constant", "cosine"] = "constant"
    """Learning-rate schedule after warm-up (paper: constant)."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    grad_clip: float = 0.0
    """Clip the global gradient norm to this value (0 = off)."""
    ema: float = 0.0
    """EMA decay of weights used by the policy (0 = off, e.g. 0.999). The reference keeps one for the
    diffusion head only; at 3k steps 0.999 did not help it (README, "differs on purpose"): set it for
    long runs."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Autocast dtype for forward/backward. 'auto': bf16 where the hardware has native bf16 (CUDA with
    bf16; CPUs with avx512_bf16/amx_bf16, Arm with the bf16 feature), else fp32 (bf16 without native
    support is ~2.5x slower); see ``baku.train.precision``. The run's config.json records the choice."""
    channels_last: bool = True
    """Run convolutions in channels-last memory format."""
    compile: bool = False
    """Wrap the model in torch.compile (60-100 s to compile on CPU)."""
    seed: int = 0
    """Seed for weights, dropout and the batch sequence."""
    init_from: str = ""
    """Pre-train -> fine-tune: start from this checkpoint's weights (a run folder, checkpoint folder or
    model.safetensors). Tensors whose name and shape match load; the action head is re-initialized when
    the action dimension, chunk or head type differ; statistics and instruction embeddings come from this
    run's data; the optimizer starts fresh; --resume continues from the run's own weights. The run
    records what loaded (``baku.train.init_from``, docs/training.md)."""
    init_strict: bool = True
    """With train.init_from: a checkpoint of another architecture (trunk width/layers/heads, encoder or
    token options, observation type) is an error naming the key; false loads only the tensors whose
    name and shape match and re-initializes the rest."""
    device: str = "auto"
    """'auto' (cuda if present), 'cpu', 'cuda'."""
    threads: int = 0
    """Torch compute threads (0 = all cores minus data workers)."""
    adapt_threads: bool = True
    """CPU, one process: use fewer compute threads while other processes keep cores busy, back to
    train.threads when they stop (``baku.train.contention``): a spinning OpenMP team beside one busy
    process ran 3-6x slower here. Changes are printed and logged (``threads`` in log.jsonl)."""
    retain_memory: bool = True
    """CPU: keep freed memory in the process (glibc mallopt) so steps do not re-fault ~1 GB of pages."""
    fused_kernels: bool = True
    """CPU: run the encoder's GroupNorm/ReLU/max-pool/FiLM groups as compiled fused kernels, in bf16 or
    fp32 as the training runs (``baku.kernels``; built on first use with the system C compiler, PyTorch
    layers if none)."""
    log_every: int = 50
    """Steps between log lines (JSONL + TensorBoard)."""
    save_every: int = 5000
    """Steps between checkpoints (one is always written at the end)."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk (oldest deleted first)."""
    val_every: int = 0
    """Steps between validation-loss evaluations (0 = only at the end)."""
    val_batches: int = 4
    """Batches per validation evaluation."""
    eval_every: int = 0
    """Steps between closed-loop evaluations in the simulator (0 = off; simulated suites only). A checkpoint
    is written at each; a child process evaluates it while training goes on (about one core); results
    land in log.jsonl / TensorBoard as eval_success and eval_success/<task>."""
    eval_tasks: str = ""
    """Comma-separated tasks for evaluation during training ('' = every trained task)."""
    eval_episodes: int = 2
    """Episodes per task for evaluation during training."""
    eval_horizon: int = 0
    """Episode horizon for evaluation during training (0 = each task's default)."""
    eval_success: Literal["any", "last"] = "any"
    """Success rule for evaluation during training (``baku eval --success``); 'last' runs every episode to
    its horizon and also logs eval_success_any / eval_success_last from the same episodes."""
    out_dir: str = "runs"
    """Parent folder of run directories."""
    run_name: str = ""
    """Run directory name (default: preset and time)."""
    progress: bool = True
    """Show a progress bar."""


@dataclass
class PolicyConfig:
    ensemble: Literal["exp", "open_loop", "first"] = "exp"
    """Temporal ensembling (exp weights), execute each chunk open-loop, or the first action only."""
    ensemble_m: float = 0.01
    """Ensembling weight exp(-m*i), i = 0 the oldest prediction (paper: 0.01)."""


@dataclass
class Config:
    preset: str = "custom"
    """Preset this config started from."""
    suite: str = "custom"
    """Suite the data comes from (metaworld, libero, dmc, xarm, custom, synthetic)."""
    demos_per_task: int = 0
    """Demonstrations per task the paper uses for this suite (informational; collection uses it)."""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)


def _preset(**kw) -> Config:
    cfg = Config()
    apply_overrides(cfg, [f"{k.replace('__', '.')}={v}" for k, v in kw.items()])
    return cfg


PRESETS: dict[str, typing.Callable[[], Config]] = {
    # Paper appendix, table "List of hyperparameters".
    "metaworld": lambda: _preset(preset="metaworld", suite="metaworld", demos_per_task=35, model__image_size=84,
                                 data__chunk=10, train__steps=600_000, train__batch_size=64, data__use_proprio=False),
    "libero": lambda: _preset(preset="libero", suite="libero", demos_per_task=50, model__image_size=128,
                              data__chunk=10, data__goal_k=50, train__steps=600_000, train__batch_size=64),
    "dmc": lambda: _preset(preset="dmc", suite="dmc", demos_per_task=500, data__obs="state", data__chunk=3,
                           train__steps=2_000_000, train__batch_size=128),
    "xarm": lambda: _preset(preset="xarm", suite="xarm", demos_per_task=15, model__image_size=128, data__chunk=20,
                            data__goal_jitter=9, train__steps=200_000, train__batch_size=64),
    # Small and fast: the synthetic toy task used by tests and the offline demo, or a first try on any data:
    # the image size and the suite (for baku eval) are the dataset's.
    # Its encoder is a quarter as wide as ResNet-18's (1/16 of the convolution FLOPs) and it trains 150 steps at lr
    # 1e-3: on the toy that matched 300 steps of the full-width encoder at lr 1e-4 in held-out loss and action
    # error (3 seeds) at a quarter of the training time (docs/performance.md, "The Quickstart's first run").
    "tiny": lambda: _preset(preset="tiny", suite="custom", model__image_size=0, model__n_layer=2,
                            model__hidden_dim=64, model__repr_dim=64, model__head_hidden=64, model__dropout=0.0,
                            model__encoder_width=16, data__chunk=4, train__steps=150, train__lr=1e-3,
                            train__batch_size=32, train__log_every=25, train__save_every=50, data__val_fraction=0.1),
}


# The baselines' settings as the authors ran them (paper appendix; reference section 5): one override set,
# used by the presets rt1-<suite> / mtact-<suite> and by ``baku compare``.
ARCH_OVERRIDES: dict[str, list[str]] = {
    "baku": [],
    "rt1": ["model.arch=rt1", "data.chunk=1", "data.history=6", "model.hidden_dim=512"],
    "mtact": ["model.arch=mtact", "data.history=1", "model.hidden_dim=512", "model.n_layer=4", "model.n_head=8",
              "train.lr=1e-5"],
}


def _arch_preset(suite: str, arch: str) -> Config:
    cfg = apply_overrides(PRESETS[suite](), ARCH_OVERRIDES[arch])
    cfg.preset = f"{arch}-{suite}"
    return cfg


for _suite in ("metaworld", "libero", "dmc", "xarm"):
    for _arch in ("rt1", "mtact"):
        PRESETS[f"{_arch}-{_suite}"] = lambda s=_suite, a=_arch: _arch_preset(s, a)


# The paper's model-size rows (4.4M / 10M / 31M / 114M) come from the trunk width, which the authors'
# code also uses as the head's hidden width. Built counts are in README (tests/test_model.py).
MODEL_SIZES = {"4.4M": 128, "10M": 256, "31M": 512, "114M": 1024}


def model_size_overrides(name: str) -> list[str]:
    if name not in MODEL_SIZES:
        raise ConfigError(f"unknown model size {name!r}; choose one of {list(MODEL_SIZES)}")
    w = MODEL_SIZES[name]
    return [f"model.hidden_dim={w}", f"model.head_hidden={w}"]


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()


def _field_types(obj) -> dict[str, Any]:
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints[f.name] for f in dataclasses.fields(obj)}


def _parse(key: str, raw: Any, typ: Any) -> Any:
    origin = typing.get_origin(typ)
    if origin is Literal:
        choices = typing.get_args(typ)
        if raw not in choices:
            raise ConfigError(f"{key}: {raw!r} is not one of {list(choices)}")
        return raw
    if origin in (list,):
        (inner,) = typing.get_args(typ)
        if isinstance(raw, str):
            raw = [s for s in raw.split(",") if s.strip()]
        return [_parse(key, r, inner) for r in raw]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if raw in (None, "none", "None"):
            return None
        return _parse(key, raw, args[0])
    try:
        if typ is bool:
            if isinstance(raw, bool):
                return raw
            if str(raw).lower() in ("1", "true", "yes", "on"):
                return True
            if str(raw).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            if isinstance(raw, float) and not raw.is_integer():
                raise ValueError
            return int(float(raw)) if isinstance(raw, str) and "e" in raw.lower() else int(raw)
        if typ is float:
            return float(raw)
        if typ is str:
            return str(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: {raw!r} is not a valid {typ.__name__}") from None
    raise ConfigError(f"{key}: unsupported type {typ}")


def set_value(cfg: Config, dotted: str, raw: Any) -> None:
    node, parts = cfg, dotted.split(".")
    for i, part in enumerate(parts):
        types_ = _field_types(node)
        if part not in types_:
            where = ".".join(parts[:i]) or "config"
            raise ConfigError(f"unknown config key {dotted!r}: {where} has no field {part!r} "
                              f"(fields: {', '.join(sorted(types_))})")
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(getattr(node, part)):
                raise ConfigError(f"{dotted!r} is a section; set one of its fields, e.g. {dotted}.<field>=...")
            setattr(node, part, _parse(dotted, raw, types_[part]))
        else:
            node = getattr(node, part)
            if not dataclasses.is_dataclass(node):
                raise ConfigError(f"unknown config key {dotted!r}: {'.'.join(parts[:i + 1])} is not a section")


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, value = item.split("=", 1)
        set_value(cfg, key.strip(), value.strip())
    validate(cfg)
    return cfg


MIN_IMAGE_SIZE = 16
"""The smallest image side the encoder takes: it downsamples by 8 before its spatial softmax."""


def validate(cfg: Config) -> None:
    checks = [
        (cfg.data.history >= 1, "data.history must be >= 1"),
        (cfg.data.chunk >= 1, "data.chunk must be >= 1"),
        (cfg.data.goal_k >= 0 and cfg.data.goal_jitter >= 0, "data.goal_k and data.goal_jitter must be >= 0"),
        (0 <= cfg.data.val_fraction < 1, "data.val_fraction must be in [0, 1)"),
        (cfg.data.augment_pad >= 0, f"data.augment_pad={cfg.data.augment_pad} must be >= 0"),
        (cfg.data.augment != "shift" or not cfg.model.image_size or 2 * cfg.data.augment_pad < cfg.model.image_size,
         f"data.augment_pad={cfg.data.augment_pad} is too large for model.image_size={cfg.model.image_size} "
         "(needs 2 * pad < size)"),
        (cfg.train.warmup_steps <= cfg.train.steps, f"train.warmup_steps={cfg.train.warmup_steps} is longer than "
         f"training (train.steps={cfg.train.steps})"),
        (all(e >= 0 for e in cfg.data.val_episodes), f"data.val_episodes: episode indices are >= 0, got "
                                                      f"{[e for e in cfg.data.val_episodes if e < 0][:1]}"),
        (not (cfg.data.val_episodes and cfg.data.val_fraction), "data.val_episodes and data.val_fraction: "
                                                                "hold out episodes by name or by fraction, not both "
                                                                "(with data.val_episodes, set data.val_fraction=0)"),
        (cfg.model.mlp_loss == "mse" or (cfg.model.head == "mlp" and cfg.model.arch == "baku"),
         f"model.mlp_loss={cfg.model.mlp_loss} applies to BAKU's MLP head (model.head=mlp, model.arch=baku); "
         f"this config has model.head={cfg.model.head}, model.arch={cfg.model.arch}"),
        (cfg.train.steps >= 1, "train.steps must be >= 1"),
        (cfg.train.time_limit_min >= 0, f"train.time_limit_min={cfg.train.time_limit_min} must be >= 0 (0 = off)"),
        (cfg.train.batch_size >= 1, "train.batch_size must be >= 1"),
        (cfg.train.lr > 0, "train.lr must be > 0"),
        (0 <= cfg.train.ema < 1, "train.ema must be in [0, 1)"),
        (cfg.train.init_strict or bool(cfg.train.init_from.strip()),
         "train.init_strict=false has no effect without train.init_from=CHECKPOINT"),
        (cfg.model.image_size == 0 or cfg.model.image_size >= MIN_IMAGE_SIZE,
         f"model.image_size={cfg.model.image_size}: use 0 (the dataset's size) or >= {MIN_IMAGE_SIZE} (the encoder "
         "downsamples by 8 before its spatial softmax)"),
        (cfg.model.encoder_width >= 8 and cfg.model.encoder_width % 8 == 0,
         f"model.encoder_width={cfg.model.encoder_width} must be a positive multiple of 8 (GroupNorm's 8 groups)"),
        (cfg.model.hidden_dim % max(cfg.model.n_head, 1) == 0, "model.hidden_dim must be divisible by model.n_head"),
        (cfg.model.n_layer >= 1 and cfg.model.n_head >= 1, "model.n_layer and model.n_head must be >= 1"),
        (0 <= cfg.model.dropout < 1, "model.dropout must be in [0, 1)"),
        (cfg.policy.ensemble_m >= 0, "policy.ensemble_m must be >= 0"),
    ]
    for ok, msg in checks + _arch_checks(cfg):
        if not ok:
            raise ConfigError(msg)


def _arch_checks(cfg: Config) -> list[tuple[bool, str]]:
    """Settings a baseline does not support: an error naming the option (docs/baselines.md)."""
    m, d, a = cfg.model, cfg.data, cfg.model.arch
    if a == "baku":
        return []
    own = f"model.arch={a}"
    return [
        (a != "rt1" or d.chunk == 1, f"data.chunk={d.chunk}: {own} predicts one action per step (no action "
                                     f"chunking); set data.chunk=1 (the rt1-<suite> presets do)"),
        (a != "mtact" or d.history == 1, f"data.history={d.history}: {own} has no observation history; set "
                                         f"data.history=1 (the mtact-<suite> presets do)"),
        (m.prompt == "text", f"model.prompt={m.prompt}: goal-image prompts are not implemented for {own}; "
                             f"use model.prompt=text"),
        (m.head == "mlp", f"model.head={m.head}: {own} has its own action head (RT-1: binned actions, MT-ACT: "
                          f"the CVAE decoder); model.head applies to model.arch=baku"),
        (m.trunk == "gpt" and m.tokens == "separate" and not m.separate_encoders,
         f"model.trunk / model.tokens / model.separate_encoders are BAKU options; {own} takes the defaults "
         f"(gpt, separate, false)"),
        (m.rt1_bins >= 2 and m.rt1_tokens >= 1, "model.rt1_bins must be >= 2 and model.rt1_tokens >= 1"),
        (m.mtact_latent >= 1 and m.mtact_ffn >= 1 and m.mtact_dec_layers >= 1,
         "model.mtact_latent, model.mtact_ffn and model.mtact_dec_layers must be >= 1"),
        (m.mtact_kl_weight >= 0 and m.mtact_backbone_lr > 0, "model.mtact_kl_weight must be >= 0 and "
                                                            "model.mtact_backbone_lr > 0"),
    ]


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> Config:
    """Rebuild a Config from ``to_dict`` output; unknown keys are an error (a config from a newer baku)."""
    cfg = Config()

    def fill(node, sub: dict, prefix: str):
        types_ = _field_types(node)
        for k, v in sub.items():
            key = f"{prefix}{k}"
            if k not in types_:
                raise ConfigError(f"unknown config key {key!r}")
            if dataclasses.is_dataclass(getattr(node, k)):
                fill(getattr(node, k), v, key + ".")
            else:
                setattr(node, k, _parse(key, v, types_[k]))

    fill(cfg, d, "")
    validate(cfg)
    return cfg


def dumps(cfg: Config) -> str:
    return json.dumps(to_dict(cfg), indent=2)
