"""A re-creation of the authors' BAKU training step, for timing beside baku's in one process.

Written from a reading of ``siddhanthaldar/BAKU`` (``baku/agent/baku.py``, ``agent/networks/
{rgb_modules,gpt,mlp,policy_head}.py``, ``read_data/{metaworld,libero}.py``, ``replay_buffer.py``,
``train.py``, ``utils.py``) and ``shared/reference/baku-reference.md``; no line of theirs is copied.
It is not baku: every choice below is the authors', including the ones baku changed.

What it keeps, because each costs time:
- **Model**: FiLM ResNet-18 stem + layer1-2 with GroupNorm (8 groups), FiLM ``(1+g)h+b`` after each
  of the 4 BasicBlocks, spatial softmax (256 keypoints) -> Linear 512; language MLP 384->512->512;
  proprio MLP P->512->512 (LIBERO); nanoGPT trunk (8 layers, 4 heads, 256 wide, dropout 0.1,
  **65 learned positions**, explicit masked-softmax attention, GELU written out in tanh form,
  **no SDPA**); deterministic head 256->256->256->q*A with tanh and a Normal(mu, 0.1) NLL.
- **Step**: fp32, NCHW, **one encoder call per camera view**, **one AdamW per module**
  (encoder, language projector, proprio projector where used, actor; lr 1e-4, wd 1e-4, each
  ``zero_grad(set_to_none=True)`` and ``step()`` every iteration), ``loss.item()`` for the logger.
- **Batch assembly** (their ``BCDataset._sample`` + ``DataLoader`` collate): episodes held in RAM
  as uint8 HWC arrays; per sample a random task, episode and start; every frame through
  PIL (``ToPILImage``) and back to a float32 CHW tensor in [0, 1] (``ToTensor``); the action chunk
  built in a float64 zero buffer with a sliding window and passed through the identity "min-max"
  (``(x - 0) / (1 - 0 + 1e-5)``); proprio concatenated from joint and gripper arrays (float64);
  for LIBERO one extra "intermediate frame" per sample (the stored public ``read_data/libero.py``
  converts it; the model never reads it); then ``default_collate`` and ``torch.as_tensor``.

What it leaves out, and why: TensorBoard writes every step (I/O, not compute); ``pin_memory``
(no CUDA here); their 2 DataLoader worker *processes*: on a 2-core machine they would compete
with the 2 compute threads (platform notes: stalls of 20x), so the benchmark runs the assembly
in the main thread and times it separately (``AuthorsData.batch``), reporting the step with and
without it. torchvision is not used (it does not import here); its two transforms are 5 lines.

Parameter counts equal the reference's: Meta-World 8,506,984, LIBERO 8,782,470
(``REFERENCE_PARAMS``; checked by ``check_params``).
"""

from __future__ import annotations

import math
import random

import numpy as np
import torch
from PIL import Image
from torch import nn
from torch.nn import functional as F

REFERENCE_PARAMS = {"metaworld": 8_506_984, "libero": 8_782_470}
BLOCK_SIZE = 65  # hard-coded in the authors' Actor
LANG_DIM, REPR = 384, 512


def orthogonal_init(m: nn.Module) -> None:
    """The authors' ``utils.weight_init``: orthogonal weights and zero biases on every Linear."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def mlp(inp: int, hidden: list[int]) -> nn.Sequential:
    """torchvision-style MLP as the authors use it: (Linear, ReLU, Dropout(0))*, Linear, Dropout(0)."""
    layers, d = [], inp
    for i, h in enumerate(hidden):
        layers.append(nn.Linear(d, h))
        if i < len(hidden) - 1:
            layers.append(nn.ReLU())
        layers.append(nn.Dropout(0.0))
        d = h
    return nn.Sequential(*layers)


# ----------------------------------------------------------------------------------------- encoder
class BasicBlock(nn.Module):
    """ResNet-18 BasicBlock with GroupNorm(8) for BatchNorm: [N, Cin, H, W] -> [N, C, H/s, W/s]."""

    def __init__(self, cin: int, c: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, c, 3, stride, 1, bias=False)
        self.gn1 = nn.GroupNorm(8, c)
        self.conv2 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.gn2 = nn.GroupNorm(8, c)
        self.down = (nn.Sequential(nn.Conv2d(cin, c, 1, stride, bias=False), nn.GroupNorm(8, c))
                     if stride != 1 or cin != c else None)

    def forward(self, x):
        y = self.gn2(self.conv2(F.relu(self.gn1(self.conv1(x)))))
        return F.relu(y + (x if self.down is None else self.down(x)))


class FilmResNet(nn.Module):
    """[N, 3, H, W] float in [0, 1] and [N, 512] language -> [N, 512] (stem, 4 FiLM'd blocks, keypoints)."""

    def __init__(self, image_size: int):
        super().__init__()
        # The stem in torchvision's order: conv -> norm -> ReLU -> max-pool (baku reorders it).
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.GroupNorm(8, 64), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        self.blocks = nn.ModuleList([BasicBlock(64, 64, 1), BasicBlock(64, 64, 1),
                                     BasicBlock(64, 128, 2), BasicBlock(128, 128, 1)])
        self.film = nn.ModuleList([nn.Linear(REPR, 2 * c) for c in (64, 64, 128, 128)])
        side = image_size
        for _ in range(3):  # stem conv, max-pool, layer2's stride
            side = (side - 1) // 2 + 1
        self.side = side
        self.keypoints = nn.Conv2d(128, 256, 1)
        # Coordinate grids as the authors build them (meshgrid over width then height, flattened).
        gx, gy = torch.meshgrid(torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij")
        self.register_buffer("pos_x", gx.reshape(1, -1))
        self.register_buffer("pos_y", gy.reshape(1, -1))
        self.proj = nn.Linear(512, REPR)

    def forward(self, x, lang):
        h = self.stem(x)
        for block, film in zip(self.blocks, self.film):
            h = block(h)
            n, c = h.shape[:2]
            beta, gamma = torch.split(film(lang).reshape(n, 2 * c, 1, 1), [c, c], 1)
            h = (1 + gamma) * h + beta
        a = F.softmax(self.keypoints(h).contiguous().view(-1, self.side * self.side), dim=-1)  # [N*256, HW]
        kx = (self.pos_x * a).sum(1, keepdim=True).view(-1, 256)
        ky = (self.pos_y * a).sum(1, keepdim=True).view(-1, 256)
        return self.proj(torch.cat([kx, ky], 1))


# ------------------------------------------------------------------------------------------- trunk
def gelu_tanh(x):
    """GELU in the tanh form, written out elementwise as nanoGPT's ``new_gelu`` does (5 kernels, not 1)."""
    return 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * torch.pow(x, 3.0))))


class Attention(nn.Module):
    """Causal self-attention with an explicit [T, T] score matrix and a masked softmax: [B, T, C] -> same."""

    def __init__(self, c: int, heads: int, dropout: float):
        super().__init__()
        self.qkv, self.out = nn.Linear(c, 3 * c), nn.Linear(c, c)
        self.drop_att, self.drop_out = nn.Dropout(dropout), nn.Dropout(dropout)
        self.heads = heads
        self.register_buffer("mask", torch.tril(torch.ones(BLOCK_SIZE, BLOCK_SIZE)).view(1, 1, BLOCK_SIZE,
                                                                                          BLOCK_SIZE))

    def forward(self, x):
        b, t, c = x.shape
        q, k, v = (z.view(b, t, self.heads, c // self.heads).transpose(1, 2) for z in self.qkv(x).split(c, 2))
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        att = self.drop_att(F.softmax(att.masked_fill(self.mask[:, :, :t, :t] == 0, float("-inf")), dim=-1))
        return self.drop_out(self.out((att @ v).transpose(1, 2).contiguous().view(b, t, c)))


class GptBlock(nn.Module):
    def __init__(self, c: int, heads: int, dropout: float):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.attn = Attention(c, heads, dropout)
        self.fc, self.proj, self.drop = nn.Linear(c, 4 * c), nn.Linear(4 * c, c), nn.Dropout(dropout)

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.drop(self.proj(gelu_tanh(self.fc(self.ln2(x)))))


class Gpt(nn.Module):
    """[B, T, 512] -> [B, T, 256]: input projection, 65 learned positions, 8 pre-LN blocks, LN, head."""

    def __init__(self, width: int = 256, layers: int = 8, heads: int = 4, dropout: float = 0.1):
        super().__init__()
        self.wte, self.wpe = nn.Linear(REPR, width), nn.Embedding(BLOCK_SIZE, width)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([GptBlock(width, heads, dropout) for _ in range(layers)])
        self.ln_f, self.lm_head = nn.LayerNorm(width), nn.Linear(width, width, bias=False)
        nn.init.normal_(self.wpe.weight, std=0.02)

    def forward(self, x):
        pos = torch.arange(x.shape[1]).unsqueeze(0)
        x = self.drop(self.wte(x) + self.wpe(pos))
        for blk in self.blocks:
            x = blk(x)
        return self.lm_head(self.ln_f(x))


class Actor(nn.Module):
    """Action token per step, GPT, deterministic head: [B, P + T*V, 512] -> mean [B, T, q*A]."""

    def __init__(self, out_dim: int, feats_per_step: int, width: int = 256):
        super().__init__()
        self.action_token = nn.Parameter(torch.randn(1, 1, 1, REPR))
        self.gpt = Gpt(width)
        self.head = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                  nn.Linear(width, out_dim), nn.Tanh())
        self.per_step = feats_per_step
        self.apply(orthogonal_init)  # as the authors' Actor: overwrites the GPT-2 init of every Linear

    def forward(self, obs, n_prompt: int):
        b, _, d = obs.shape
        steps = obs[:, n_prompt:].reshape(b, -1, self.per_step, d)
        tok = self.action_token.repeat(b, steps.shape[1], 1, 1)
        x = torch.cat([obs[:, :n_prompt], torch.cat([steps, tok], dim=-2).view(b, -1, d)], dim=1)
        f = self.gpt(x)[:, n_prompt:]
        return self.head(f[:, self.per_step::self.per_step + 1])


# ------------------------------------------------------------------------------------------- agent
class AuthorsAgent:
    """The authors' ``BCAgent`` reduced to what ``update`` runs for the text prompt, no history.

    cams: pixel keys in order; proprio: proprio width (0: none); action_dim A; chunk q.
    """

    def __init__(self, cams: list[str], image_size: int, action_dim: int, proprio: int = 0, chunk: int = 10,
                 lr: float = 1e-4):
        self.cams, self.proprio_key = cams, "proprioceptive" if proprio else None
        self.encoder = FilmResNet(image_size)
        self.language_projector = mlp(LANG_DIM, [REPR, REPR])
        self.language_projector.apply(orthogonal_init)
        self.modules = {"encoder": self.encoder, "language_projector": self.language_projector}
        if proprio:
            self.proprio_projector = mlp(proprio, [REPR, REPR])
            self.proprio_projector.apply(orthogonal_init)
            self.modules["proprio_projector"] = self.proprio_projector
        self.actor = Actor(action_dim * chunk, len(cams) + bool(proprio))
        self.modules["actor"] = self.actor
        # One optimizer per module, all stepped every iteration (four for LIBERO, three for Meta-World).
        self.opts = [torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=1e-4) for m in self.modules.values()]
        for m in self.modules.values():
            m.train()

    def parameters(self):
        return [p for m in self.modules.values() for p in m.parameters()]

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def loss(self, batch: dict) -> torch.Tensor:
        data = {k: torch.as_tensor(v) for k, v in batch.items()}  # their utils.to_torch
        action = data["actions"].float()  # [B, 1, q, A] (float64 from the dataset)
        b, t = action.shape[:2]
        lang = self.language_projector(data["task_emb"].float()[:, None].repeat(1, t, 1))  # [B, T, 512]
        lang_flat = lang.reshape(b * t, REPR)
        feats = []
        for key in self.cams:  # one encoder call per camera view
            px = data[key].float()
            feats.append(self.encoder(px.reshape(b * t, *px.shape[2:]), lang_flat).reshape(b, t, REPR))
        if self.proprio_key:
            feats.append(self.proprio_projector(data[self.proprio_key].float()))
        obs = torch.cat(feats, dim=-1).view(b, -1, REPR)
        obs = torch.cat([lang[:, -1:], obs], dim=1)  # the language token is the prompt
        mu = self.actor(obs, 1)
        target = action.reshape(b, t, -1)
        std = torch.full_like(mu, 0.1)
        return -torch.distributions.Normal(mu, std, validate_args=False).log_prob(target).mean()

    def update(self, batch: dict) -> float:
        loss = self.loss(batch)
        for o in self.opts:
            o.zero_grad(set_to_none=True)
        loss.backward()
        for o in self.opts:
            o.step()
        return loss.item()  # their logger reads every metric every step


def check_params(agent: AuthorsAgent, config: str) -> int:
    """The agent's trainable parameter count; raises unless it is the reference's for ``config``."""
    n = agent.num_params()
    if n != REFERENCE_PARAMS[config]:
        raise AssertionError(f"authors' step for {config}: {n:,} parameters, reference {REFERENCE_PARAMS[config]:,}")
    return n


# -------------------------------------------------------------------------------------------- data
def to_pil_to_tensor(frame: np.ndarray) -> torch.Tensor:
    """torchvision's ``ToPILImage()`` then ``ToTensor()`` on a uint8 [H, W, 3] frame -> float32 [3, H, W]."""
    pic = Image.fromarray(frame)  # mode inferred: "RGB" for uint8 [H, W, 3], as ToPILImage picks
    img = torch.from_numpy(np.array(pic, np.uint8, copy=True)).view(pic.size[1], pic.size[0], len(pic.getbands()))
    return img.permute(2, 0, 1).contiguous().to(torch.float32).div(255)


class AuthorsData:
    """Episodes in RAM and the authors' per-sample work; ``batch(64)`` is one collated batch.

    episodes[task] = list of dicts with "pixels"[, "pixels_egocentric"]: uint8 [T, H, W, 3],
    "actions": [T, A], optional "joint_states" [T, 7] / "gripper_states" [T, 2]; task_emb[task]: [384].
    """

    def __init__(self, episodes: dict[int, list[dict]], task_emb: dict[int, np.ndarray], cams: list[str],
                 chunk: int = 10, proprio: bool = False, intermediate_frame: bool = False, seed: int = 2):
        self.episodes, self.task_emb, self.cams = episodes, task_emb, cams
        self.q, self.proprio, self.inter = chunk, proprio, intermediate_frame
        random.seed(seed)
        np.random.seed(seed)

    def sample(self) -> dict:
        task = random.randint(0, len(self.episodes) - 1)
        ep = random.choice(self.episodes[task])
        acts = ep["actions"]
        length = len(ep["pixels"])
        s = np.random.randint(0, length - 1)  # history 1; the last start is never drawn, as theirs
        out = {key: torch.stack([to_pil_to_tensor(f) for f in ep[key][s:s + 1]]) for key in self.cams}
        if self.proprio:
            prop = np.concatenate([ep["joint_states"][s:s + 1], ep["gripper_states"][s:s + 1]], axis=-1)
            out["proprioceptive"] = (prop - 0) / (1 - 0 + 1e-5)
        n = self.q  # history 1 + q - 1 actions, zero-padded past the end
        buf = np.zeros((n, acts.shape[-1]))
        buf[:min(len(acts), s + n) - s] = acts[s:s + n]
        window = np.lib.stride_tricks.sliding_window_view(buf, (self.q, acts.shape[-1]))[:, 0]  # [1, q, A]
        out["actions"] = (window - 0) / (1 - 0 + 1e-5)
        if self.inter:
            out["intermediate_frames"] = torch.stack([to_pil_to_tensor(ep["pixels"][min(s + 50, length - 1)])])
        out["task_emb"] = self.task_emb[task]
        return out

    def batch(self, batch_size: int = 64) -> dict:
        return torch.utils.data.default_collate([self.sample() for _ in range(batch_size)])
