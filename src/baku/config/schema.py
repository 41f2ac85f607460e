"""The config's typed sections: data, model, training, policy; every field with its default and meaning.

Values are set through :mod:`baku.config.overrides` (dotted ``section.key=value``), checked by
:mod:`baku.config.validate`; the named starting points are in :mod:`baku.config.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from baku.errors import BakuError


class ConfigError(BakuError, ValueError):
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
    to [0, 1] for xArm; min/max works for any robot's action range (docs/training.md, "differs from the authors' code":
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
    from 3,000 to 4,000 steps the reconstruction error fell only 1.3% (docs/training.md, "differs from the authors' code")."""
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
    diffusion head only; at 3k steps 0.999 did not help it (docs/training.md, "differs from the authors' code"): set it for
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
