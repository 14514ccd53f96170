"""Architecture of the DSDrive model: one frozen config with named presets.

Deployment knobs (precision, threads, tick rate, budgets) do not live here: see
quantize/ and profiles/. This module imports no torch, so the runtime can read it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

# Sensor geometry (MODEL_SPEC section 2). Fixed for every preset: the runtime's
# preprocessing and the ONNX stage shapes depend on it.
FRONT_SIZE = 224            # front camera crop, px
SIDE_SIZE = 128             # left / right / rear / focus crops, px
MAX_POINTS = 40000          # LiDAR points per frame after pad/cut
POINT_FEATURES = 4          # x, y, z, intensity
TOKENS_PER_FRAME = 4        # Q-Former queries per frame
VISUAL_TOKENS = 106         # 100 BEV + 1 traffic light + 5 waypoint tokens
N_WAYPOINTS = 5             # (x, y) points, 0.5 s apart


@dataclass(frozen=True)
class VisionConfig:
    """Memfuser vision encoder: ResNet-50d over 5 views, PointPillars, transformer."""
    d_model: int = 256
    n_heads: int = 8
    ffn_dim: int = 2048
    enc_layers: int = 1
    dec_layers: int = 3
    resnet_layers: tuple[int, ...] = (3, 4, 6, 3)
    resnet_stem_width: int = 32              # deep stem: 3 convs, widths (32, 32, 64)
    resnet_widths: tuple[int, ...] = (64, 128, 256, 512)   # bottleneck widths, x4 out
    pillar_features: int = 32               # PointNet width
    lidar_channels: tuple[int, ...] = (32, 64, 64)         # three conv blocks
    lidar_layers: tuple[int, ...] = (4, 6, 6)              # convs per block
    lidar_up_channels: int = 64             # per transposed conv; concat = 3x this
    # BEV grid: x in [-25, 35) m, y in [-30, 30) m at 4 px/m -> 240 x 240.
    x_range: tuple[float, float] = (-25.0, 35.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    pixels_per_metre: int = 4
    bev_size: int = 50                      # cells after crop, 1 m each
    bev_pool: int = 10                      # pooled to 10 x 10 = 100 tokens
    n_waypoint_queries: int = 5
    n_light_queries: int = 1

    @property
    def resnet_out(self) -> int:
        return self.resnet_widths[-1] * 4

    @property
    def grid_size(self) -> int:
        return int((self.x_range[1] - self.x_range[0]) * self.pixels_per_metre)


@dataclass(frozen=True)
class QFormerConfig:
    """BERT-shaped Q-Former with cross-attention every `cross_every` layers."""
    hidden: int = 768
    n_layers: int = 12
    n_heads: int = 12
    ffn_dim: int = 3072
    cross_every: int = 2
    n_query: int = TOKENS_PER_FRAME
    max_positions: int = 512
    ln_eps: float = 1e-12
    # True: the word table is the backbone's token table times a fixed seeded projection
    # to `hidden` (edge.model.build.derive_qformer_words): derived, never trained nor
    # shipped (a compact Q-Former's own 49152-row table would be most of its weights).
    words_from_backbone: bool = False


@dataclass(frozen=True)
class Llama3RopeScaling:
    factor: float = 32.0
    low_freq_factor: float = 1.0
    high_freq_factor: float = 4.0
    original_max_positions: int = 8192


@dataclass(frozen=True)
class BackboneConfig:
    """LLaMA decoder (GQA, RoPE, RMSNorm, SwiGLU); its LM head is not used."""
    dim: int = 576
    n_layers: int = 30
    n_heads: int = 9
    n_kv_heads: int = 3
    ffn_dim: int = 1536
    vocab_size: int = 49152
    rope_theta: float = 100000.0
    rope_scaling: Llama3RopeScaling | None = None
    norm_eps: float = 1e-5
    tie_embeddings: bool = True

    @property
    def head_dim(self) -> int:
        return self.dim // self.n_heads


@dataclass(frozen=True)
class ReasoningConfig:
    """Qwen2-style decoder layers over [context hidden states ; answer tokens].

    Width is the backbone's dim. The answer tokens are embedded with the backbone's
    token table and the vocabulary projection is tied to it (no second V x D table).
    """
    n_layers: int = 2
    n_heads: int = 9
    n_kv_heads: int = 3
    ffn_dim: int = 1536
    context_frames: int = 4        # newest frames whose 4 tokens form the context
    max_new_tokens: int = 128
    repeat_penalty: float = 1.3    # CTRL-style: logit / p if > 0 else logit * p
    rope_theta: float = 10000.0
    norm_eps: float = 1e-6

    @property
    def max_seq_len(self) -> int:
        # context rows + BOS + generated tokens
        return self.context_frames * TOKENS_PER_FRAME + 1 + self.max_new_tokens


@dataclass(frozen=True)
class HistoryConfig:
    """LMDrive agent's history rules (MODEL_SPEC section 5)."""
    stride: int = 4                 # the LLM sees frames 0, 4, 8, ... plus the newest
    max_frames: int = 400           # buffer longer than this -> reset
    end_threshold: float = 0.75     # P(end) above this -> reset after the step
    max_instruction_tokens: int = 64
    max_notice_tokens: int = 64     # all notices of one history together

    @property
    def max_frames_in_sequence(self) -> int:
        return (self.max_frames - 1) // self.stride + 2   # strided + transient newest


@dataclass(frozen=True)
class ModelConfig:
    name: str
    vision: VisionConfig = field(default_factory=VisionConfig)
    qformer: QFormerConfig = field(default_factory=QFormerConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    reasoning: ReasoningConfig = field(default_factory=ReasoningConfig)
    history: HistoryConfig = field(default_factory=HistoryConfig)

    @property
    def max_seq_len(self) -> int:
        """Longest backbone sequence: instruction + notices + every frame's 4 tokens."""
        h = self.history
        return (h.max_instruction_tokens + h.max_notice_tokens
                + TOKENS_PER_FRAME * h.max_frames_in_sequence)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict, where: str = "") -> "ModelConfig":
        """Build from `to_dict()`'s layout, checked against the declared field types
        (edge.schema: every field required, none unknown), LIMITS and the cross-field
        rules (check_config); ConfigError names the first bad field after `where`
        (`model.backbone.n_heads`)."""
        from edge.schema import JSON_WORDS, SchemaError, convert
        try:
            cfg = convert(d, ModelConfig, JSON_WORDS, required=True, prefix=where)
        except SchemaError as e:
            raise ConfigError(str(e)) from None
        _check_limits(cfg, where)
        try:
            check_config(cfg)
        except ConfigError as e:
            raise ConfigError(f"{where}{e}") from None
        return cfg


class ConfigError(ValueError):
    """A model config that cannot be used; the message names the field (`history.stride`)."""


# Sane ranges, inclusive, for every number a config holds (a manifest is untrusted input:
# these also bound what the runtime preallocates). Ints not named: 1..MAX_INT.
MAX_INT = 1 << 16
LIMITS: dict[str, tuple[float, float]] = {
    "backbone.vocab_size": (2, 1 << 20),
    "backbone.n_layers": (1, 256), "reasoning.n_layers": (1, 256),
    "qformer.n_layers": (1, 256), "vision.enc_layers": (0, 64), "vision.dec_layers": (1, 64),
    "history.max_frames": (1, 100_000), "qformer.max_positions": (1, 1 << 20),
    "backbone.rope_scaling.original_max_positions": (1, 1 << 24),
    "backbone.rope_theta": (1.0, 1e9), "reasoning.rope_theta": (1.0, 1e9),
    "backbone.norm_eps": (1e-30, 0.1), "reasoning.norm_eps": (1e-30, 0.1),
    "qformer.ln_eps": (1e-30, 0.1),
    "reasoning.repeat_penalty": (0.01, 100.0), "history.end_threshold": (0.0, 1.0),
    "backbone.rope_scaling.factor": (1e-3, 1e3),
    "backbone.rope_scaling.low_freq_factor": (1e-3, 1e3),
    "backbone.rope_scaling.high_freq_factor": (1e-3, 1e3),
    "vision.x_range": (-1000.0, 1000.0), "vision.y_range": (-1000.0, 1000.0),
}


def _check_limits(obj, where: str, path: str = "") -> None:
    """Every number within LIMITS (ints 1..MAX_INT, floats within 1e9 unless named), every
    list 1 to 16 items, every string 1 to 200 characters and not blank. where: the
    messages' prefix; path: the LIMITS key so far."""
    for f in fields(obj):
        v, name = getattr(obj, f.name), f"{path}{f.name}"
        key = where + name
        if hasattr(v, "__dataclass_fields__"):
            _check_limits(v, where, name + ".")
            continue
        if isinstance(v, tuple) and not 1 <= len(v) <= 16:
            raise ConfigError(f"{key} must be a list of 1 to 16 numbers, got {len(v)} items")
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, str) and (not x.strip() or len(x) > 200):
                raise ConfigError(f"{key} must be a non-empty string, got {x!r:.60}")
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                lo, hi = LIMITS.get(name, (1, MAX_INT) if isinstance(x, int) else (-1e9, 1e9))
                if not lo <= x <= hi:
                    raise ConfigError(f"{key} must be in [{lo:g}, {hi:g}], got {x!r}")


def _divides(a: int, b: int, what: str) -> None:
    if b % a:
        raise ConfigError(what)


def check_config(cfg: "ModelConfig") -> None:
    """Cross-field rules the model's shapes rely on (ConfigError naming the fields)."""
    v, q, bb, r, h = cfg.vision, cfg.qformer, cfg.backbone, cfg.reasoning, cfg.history
    _divides(v.n_heads, v.d_model, "vision.d_model must be a multiple of vision.n_heads")
    _divides(q.n_heads, q.hidden, "qformer.hidden must be a multiple of qformer.n_heads")
    if q.n_query != TOKENS_PER_FRAME:
        raise ConfigError(f"qformer.n_query must be {TOKENS_PER_FRAME} (tokens per frame)")
    for sec, heads, kv in (("backbone", bb.n_heads, bb.n_kv_heads),
                           ("reasoning", r.n_heads, r.n_kv_heads)):
        _divides(heads, bb.dim, f"backbone.dim must be a multiple of {sec}.n_heads")
        _divides(kv, heads, f"{sec}.n_heads must be a multiple of {sec}.n_kv_heads")
        if (bb.dim // heads) % 2:
            raise ConfigError(f"backbone.dim / {sec}.n_heads must be even (RoPE pairs)")
    if len(v.resnet_layers) != len(v.resnet_widths):
        raise ConfigError("vision.resnet_layers and vision.resnet_widths must have one item "
                          "per stage each")
    if len(v.lidar_channels) != len(v.lidar_layers):
        raise ConfigError("vision.lidar_channels and vision.lidar_layers must have one item "
                          "per block each")
    for name, (lo, hi) in (("x_range", v.x_range), ("y_range", v.y_range)):
        if not lo < hi:
            raise ConfigError(f"vision.{name} must be (low, high) with low < high")
    if not 1 <= v.bev_size <= v.grid_size or v.bev_size % v.bev_pool:
        raise ConfigError("vision.bev_size must fit the BEV grid and be a multiple of "
                          "vision.bev_pool")
    if v.bev_pool ** 2 + v.n_light_queries + v.n_waypoint_queries != VISUAL_TOKENS:
        raise ConfigError(f"vision: bev_pool^2 + n_light_queries + "
                          f"n_waypoint_queries must be {VISUAL_TOKENS} visual tokens")
    rs = bb.rope_scaling
    if rs is not None and not rs.low_freq_factor < rs.high_freq_factor:
        raise ConfigError("backbone.rope_scaling.low_freq_factor must be below high_freq_factor")
    if h.max_frames < h.stride:
        raise ConfigError("history.max_frames must be at least history.stride")


# The compact encoder for two CPU cores (issue "the car sees"): the same interfaces as
# LMDrive's (5 views + LiDAR -> BEV queries -> 106 pooled tokens -> Q-Former -> 4 tokens),
# 1.7 GFLOP a frame against LMDrive's 53 (torch.utils.flop_counter, convs and matmuls):
# a ResNet-D of one bottleneck per stage at a quarter of ResNet-50's widths, one encoder
# and one decoder layer with FFN 512, 16-channel pillars at 0.5 m, and a 20 x 20 BEV
# grid at 2 m (x -2..38 m ahead, y +-20 m; the pillars see -12..48 m by +-30 m).
COMPACT_VISION = VisionConfig(
    d_model=256, n_heads=8, ffn_dim=512, enc_layers=1, dec_layers=1,
    resnet_layers=(1, 1, 1, 1), resnet_stem_width=8, resnet_widths=(16, 32, 64, 128),
    pillar_features=16, lidar_channels=(16, 32, 32), lidar_layers=(2, 2, 2),
    lidar_up_channels=32, x_range=(-12.0, 48.0), y_range=(-30.0, 30.0), pixels_per_metre=2,
    bev_size=20, bev_pool=10)
# A 4-layer, 256-wide Q-Former (FFN 512) over 16 instruction tokens (the world's instructions have at
# most 9), its word table derived from the backbone's.
COMPACT_QFORMER = QFormerConfig(hidden=256, n_layers=4, n_heads=4, ffn_dim=512,
                                max_positions=64, words_from_backbone=True)

SMOL = ModelConfig(name="smol", vision=COMPACT_VISION, qformer=COMPACT_QFORMER,
                   history=HistoryConfig(max_instruction_tokens=16))
# SmolLM2 with LMDrive's own encoder and BERT-base Q-Former (its checkpoints' keys).
SMOL_LMDRIVE = ModelConfig(name="smol-lmdrive")

TINY = ModelConfig(
    name="tiny",
    vision=VisionConfig(d_model=32, n_heads=2, ffn_dim=64, resnet_layers=(1, 1, 1, 1),
                        resnet_stem_width=8, resnet_widths=(8, 16, 16, 16),
                        pillar_features=8, lidar_channels=(8, 8, 8), lidar_layers=(1, 1, 1),
                        lidar_up_channels=8),
    qformer=QFormerConfig(hidden=32, n_layers=2, n_heads=2, ffn_dim=64),
    backbone=BackboneConfig(dim=64, n_layers=2, n_heads=4, n_kv_heads=2, ffn_dim=128),
    reasoning=ReasoningConfig(n_layers=1, n_heads=4, n_kv_heads=2, ffn_dim=128,
                              max_new_tokens=16),
)

LLAMA_1B = ModelConfig(
    name="llama-1b",
    backbone=BackboneConfig(dim=2048, n_layers=16, n_heads=32, n_kv_heads=8, ffn_dim=8192,
                            vocab_size=128256, rope_theta=500000.0,
                            rope_scaling=Llama3RopeScaling()),
    reasoning=ReasoningConfig(n_heads=32, n_kv_heads=8, ffn_dim=8192),
)

PRESETS: dict[str, ModelConfig] = {c.name: c for c in (TINY, SMOL, SMOL_LMDRIVE, LLAMA_1B)}
DEFAULT_PRESET = "smol"


def get_preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None


def with_overrides(cfg: ModelConfig, **sections) -> ModelConfig:
    """Return cfg with whole sections replaced, e.g. with_overrides(cfg, backbone=bb)."""
    return replace(cfg, **sections)
