"""Pre-train -> fine-tune: ``train.init_from=CHECKPOINT`` starts a new run from another run's weights.

E.g. train on LIBERO-90, then ``baku train libero data.path=data/libero10 train.init_from=runs/l90``.
Every tensor of the new model falls in one of four groups, decided here and reported:

- **from the data** (never loaded): the normalizer's statistics and the instruction-embedding table
  (``instr_emb``) are this run's dataset's; ``build`` has already embedded its instructions.
- **loaded**: name and shape match the source's (the image encoder, language projector, trunk, action
  token, ...; images of another size load too: the encoder ends in a spatial softmax).
- **re-initialized, with the reason**: the whole action head when the head type, action dimension or
  chunk differ (or any head tensor's shape: ``model.gmm_modes``, ``model.head_hidden``, ...); a proprio
  or state projector of another input width or one the source lacks; a separate encoder for a camera
  the source has no encoder for; the position table (GPT) or first layer (MLP trunk) and the concat
  merge layer when the token sequence differs (another number of cameras, proprio, history or prompt).
  Re-initialized tensors keep this run's fresh initialization (``baku.models.init``, seeded by
  ``train.seed``).
- an **architecture mismatch** (``ARCH_KEYS``: trunk width, layers, heads, encoder options, observation
  type), or a shape mismatch anywhere else, makes loading meaningless: ``ConfigError`` naming the key,
  unless ``train.init_strict=false``, which loads only the tensors whose name and shape match and
  re-initializes the rest (each reported).

A loaded fitted head (BeT k-means bins, VQ-BeT VQ-VAE) keeps its fitted stage and is not re-fitted:
its classifier and offsets were trained against those bins. The optimizer starts fresh (AdamW moments
belong to the source's data and learning-rate schedule). Both as the authors' ``load_bc=true
bc_weight=...``, which loads a snapshot with new optimizers and keeps its fitted k-means / VQ-VAE.
A run resumed with ``--resume`` continues from its own checkpoint and never reads the source again;
its checkpoints carry the original run's record forward.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file

from baku.config import Config, ConfigError
from baku.kernels.cache import sha256 as file_sha256  # streamed, 1 MiB blocks
from baku.train import checkpoint as ckpt

# Config keys whose difference makes the source's weights meaningless for this model.
ARCH_KEYS = ("model.arch", "model.repr_dim", "model.hidden_dim", "model.trunk", "model.n_layer", "model.n_head",
             "model.tokens", "model.film", "model.separate_encoders", "model.language", "data.obs")
DATA_PREFIXES = ("normalizer.", "instr_emb")  # statistics and instruction embeddings: this run's data
LAYOUT_KEYS = ("trunk.wpe.weight", "trunk.net.0.weight", "merge.weight")  # sized by the token sequence


@dataclass
class InitReport:
    """What ``init_from`` did; stored in the run's ``init_from.json`` and in every checkpoint's metadata."""

    source: str  # the resolved checkpoint folder
    step: int  # the source's training step
    sha256: str  # of the source's model.safetensors
    strict: bool
    loaded: list[str] = field(default_factory=list)
    reinitialized: dict[str, str] = field(default_factory=dict)  # key -> why
    from_data: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)  # source tensors this model has no place for
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """Human-readable lines: keys grouped by module and reason."""
        lines = [f"init_from: {self.source} (step {self.step}, sha256 {self.sha256[:16]}): loaded "
                 f"{len(self.loaded)} tensors, re-initialized {len(self.reinitialized)}, "
                 f"{len(self.from_data)} from this run's data (statistics, instruction embeddings)"]
        groups: dict[tuple[str, str], int] = {}
        for k, why in self.reinitialized.items():
            g = (_group(k) if _group(k) != k else _module(k), why)
            groups[g] = groups.get(g, 0) + 1
        lines += [f"  re-initialized {mod}* ({n} tensor{'s' * (n > 1)}): {why}" for (mod, why), n in groups.items()]
        if self.unused:
            lines.append(f"  not used from the source: {', '.join(sorted({_module(k) + '*' for k in self.unused}))}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _module(key: str) -> str:
    """'head.net.0.weight' -> 'head.'; 'encoders.1.stem.0.weight' -> 'encoders.1.'."""
    parts = key.split(".")
    return ".".join(parts[:2 if parts[0] == "encoders" and len(parts) > 2 else 1]) + "."


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d.get(part, {}) if isinstance(d, dict) else {}
    return d if d != {} else None


def _head_reason(src_cfg: dict, src_spec: dict, cfg: Config, model, src: dict, own: dict) -> str | None:
    """Why the head cannot load (None: it loads whole)."""
    if src_cfg["model"]["head"] != cfg.model.head:
        return f"model.head {src_cfg['model']['head']} in the source, {cfg.model.head} here"
    if int(src_spec["action_dim"]) != model.spec.action_dim:
        return f"action dimension {src_spec['action_dim']} in the source, {model.spec.action_dim} here"
    if int(src_cfg["data"]["chunk"]) != cfg.data.chunk:
        return f"data.chunk {src_cfg['data']['chunk']} in the source, {cfg.data.chunk} here"
    for k, v in own.items():
        if k.startswith("head.") and (k not in src or src[k].shape != v.shape):
            was = list(src[k].shape) if k in src else "absent"
            return (f"head tensor {k} is {was} in the source, {list(v.shape)} here (head options such as "
                    f"model.head_hidden / model.head_layers or the head's own sizes differ)")
    return None


def _input_reason(key: str, src: dict, src_spec: dict, model) -> str:
    """Why a proprio/state projector tensor does not load."""
    name = "proprio" if key.startswith("proprio_proj.") else "state"
    if key not in src:
        return f"the source has no {name} projector (it did not use {name})"
    width = src_spec.get(f"{name}_dim", "?")
    return f"{name} width {width} in the source, {getattr(model.spec, name + '_dim')} here"


def _layout(src_cfg: dict, src_spec: dict, src: dict, model) -> str:
    cams = len(src_spec.get("cameras") or [])
    had = any(k.startswith("proprio_proj.") for k in src)
    return (f"the token sequence differs (source: {cams} camera(s), proprio token {'yes' if had else 'no'}, history "
            f"{src_cfg['data']['history']}, prompt {src_cfg['model']['prompt']}; here: {len(model.cameras)} "
            f"camera(s), proprio token {'yes' if model.use_proprio else 'no'}, history {model.history}, prompt "
            f"{model.cfg.model.prompt})")


def _group(key: str) -> str:
    """The unit that loads or re-initializes together: a whole input projector, one layout-sized layer."""
    if key.startswith(("proprio_proj.", "state_proj.")):
        return key.split(".")[0] + "."
    if key.rsplit(".", 1)[0] + ".weight" in LAYOUT_KEYS:
        return key.rsplit(".", 1)[0] + "."
    return key


def plan(model, cfg: Config, path, strict: bool = True) -> tuple[InitReport, dict[str, torch.Tensor]]:
    """Decide every tensor's group; returns the report and the tensors to load. Raises ConfigError on an
    architecture mismatch when ``strict``; ``CheckpointError`` when ``path`` is not a checkpoint."""
    ck = ckpt.resolve(path)
    meta = ckpt.read_meta(ck)
    src_cfg, src_spec = meta["config"], meta["spec"]
    report = InitReport(source=str(ck.resolve()), step=int(meta["step"]),
                        sha256=file_sha256(ck / ckpt.MODEL_FILE), strict=strict)
    here = {"model": vars(cfg.model), "data": vars(cfg.data)}
    for key in ARCH_KEYS:
        was, now = _get(src_cfg, key), _get(here, key)
        if was is not None and was != now:
            msg = f"{key}={was} in the source checkpoint {ck}, {key}={now} here"
            if strict:
                raise ConfigError(f"train.init_from: {msg}: its weights do not fit this architecture (set {key}="
                                  f"{was}, or pass train.init_strict=false to load only the tensors whose name and "
                                  f"shape match)")
            report.notes.append(msg + " (train.init_strict=false: only matching tensors load)")
    if src_spec.get("image_size") and model.spec.image_size and src_spec["image_size"] != model.spec.image_size:
        report.notes.append(f"images are {model.spec.image_size}px here, {src_spec['image_size']}px in the source "
                            f"(the encoder loads: its spatial softmax takes any size)")
    src = load_file(str(ck / ckpt.MODEL_FILE))
    own = model.state_dict()
    head_why = _head_reason(src_cfg, src_spec, cfg, model, src, own)
    if head_why is None and src_spec.get("action_meaning") and model.spec.action_meaning \
            and src_spec["action_meaning"] != model.spec.action_meaning:
        report.notes.append(f"the action head loaded (same dimension) but the actions mean "
                            f"{model.spec.action_meaning} here, {src_spec['action_meaning']} in the source")
    n_src_enc = len({k.split(".")[1] for k in src if k.startswith("encoders.")})
    # A projector or layout-sized layer with one mismatched tensor is re-initialized whole (no bias
    # loaded beside a fresh weight): a group matches only when all its tensors do.
    mismatched = {_group(k) for k, v in own.items() if k not in src or src[k].shape != v.shape}
    take: dict[str, torch.Tensor] = {}
    for k, v in own.items():
        same = k in src and src[k].shape == v.shape and _group(k) not in mismatched
        if k.startswith(DATA_PREFIXES):
            report.from_data.append(k)
        elif k.startswith("head."):
            if head_why is None:
                take[k] = src[k]
            else:
                report.reinitialized[k] = head_why
        elif k.startswith(("proprio_proj.", "state_proj.")) and not same:
            report.reinitialized[k] = _input_reason(k, src, src_spec, model)
        elif k.startswith("encoders.") and int(k.split(".")[1]) >= n_src_enc:
            report.reinitialized[k] = (f"camera {model.cameras[int(k.split('.')[1])]!r} has no encoder in the "
                                       f"source ({n_src_enc} encoder(s))")
        elif _group(k) != k and k in src and not same:
            report.reinitialized[k] = _layout(src_cfg, src_spec, src, model)
        elif same:
            take[k] = src[k]
        else:
            was = list(src[k].shape) if k in src else "absent"
            if strict:
                raise ConfigError(f"train.init_from: tensor {k} is {was} in {ck}, {list(v.shape)} here: the "
                                  f"checkpoint is of another architecture (pass train.init_strict=false to load only "
                                  f"the tensors whose name and shape match)")
            report.reinitialized[k] = (f"{'absent from' if k not in src else 'another shape in'} the source "
                                       f"(train.init_strict=false)")
    report.loaded = sorted(take)
    report.unused = sorted(k for k in src if k not in own and not k.startswith(DATA_PREFIXES))
    return report, take


def init_from(model, cfg: Config, path, strict: bool = True) -> InitReport:
    """Load ``path``'s matching tensors into ``model`` in place (see the module docstring)."""
    report, take = plan(model, cfg, path, strict)
    with torch.no_grad():  # copy_ keeps each tensor's device, dtype and (channels-last) strides
        own = model.state_dict()
        for k, v in take.items():
            own[k].copy_(v)
    return report


def apply(model, cfg: Config, meta: dict, run_dir: Path, resuming: bool, rank: int = 0) -> InitReport | None:
    """The trainer's step, after the model is built and before the optimizer and any pre-fit: on a new run
    with ``train.init_from`` load it, record the report in ``meta`` (every checkpoint) and
    ``<run>/init_from.json``; on a resumed run load nothing and carry the run's record forward."""
    if resuming:
        prior = ckpt.read_meta(run_dir).get("init_from")
        if prior is not None:
            meta["init_from"] = prior
        return None
    if not cfg.train.init_from:
        return None
    try:
        report = init_from(model, cfg, cfg.train.init_from, strict=cfg.train.init_strict)
    except ckpt.CheckpointError as e:
        raise ConfigError(f"train.init_from={cfg.train.init_from}: {e}") from None
    meta["init_from"] = report.to_dict()
    if rank == 0:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        (Path(run_dir) / "init_from.json").write_text(json.dumps(report.to_dict(), indent=1))
        print(report.summary(), flush=True)
    return report
