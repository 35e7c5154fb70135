"""The paper's multi-future predictor (Berlincioni et al., ICPR 2020), batched for speed.

past (B, 20, 2) ──traj GRU 2×W──▶ past code (B, W)
crops (B, 3, S, S) uint8 ──one-hot──▶ CNN (4 conv blocks, ELU, FC) per crop ──concat──▶ blend
    ──▶ context (B, W)
controller GRU cell (W): h₀ = context, input = past code, run K times; σ(W·h_k) ⊙ context = attended code k
decoder GRU 3×W (dropout 0.2) over 40 steps, the K codes batched as B·K sequences ──linear──▶ offsets
    ──cumsum──▶ positions (B, K, 40, 2), metres, canonical frame.
With `velocity_prior` (ours, default) the offsets are residuals over the last observed step, so an untrained
model starts at the constant-velocity baseline.
With `anchors` (ours, default) future k is also offset by a fixed anchor trajectory (K, 40, 2), the k-th
k-means centre of the training futures around that baseline (`fit_anchors`, set by `predictor.train`): the K
heads start apart (slower, faster, left, right, ...) instead of as K copies of one guess.
With `prior` "mlp" (ours; predictor.train's default since recipe 6) the decoded paths are residuals over the K
futures of a past-only MLP (`predictor.baselines.MLPBaseline`) fitted on the training samples when training
starts and then frozen, in place of the velocity prior and the anchors: an untrained model starts as the MLP
baseline, and the map network learns what the map adds. "linear": residuals over a least-squares affine map of
the 20 past points (plus the anchors around it).

The three crops (left, straight, right, in front of the vehicle) are cut by `predictor.data.cut_crops` from
the geometry in `ModelConfig`; the model receives them as uint8 labels and one-hots them itself.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import nn

from predictor.baselines import MLPBaseline
from predictor.metrics import LinearRegressor, slope_weights
from synthtraj.settings import check, setting

PRIORS = ("velocity", "linear", "mlp")
MAX_WIDTH = 4096
# what a checkpoint written before a field existed ran with, where that differs from today's default
LEGACY = {"prior": "velocity", "anchors": True}
# settings deleted since, and the one value the code still runs: a checkpoint holding another is refused
DELETED = {"velocity_points": 2}


@dataclass
class ModelConfig:
    """Hyper-parameters, each with its default, range and help (synthtraj.settings): the paper's network
    (`width` 256 everywhere), residuals over a past-only MLP's K futures (ours; the paper's head: prior
    velocity without velocity_prior and anchors, `--preset paper`)."""

    past_len: int = setting(20, "Observed points, 10 Hz (2 s).", range="[2, 1000]")
    future_len: int = setting(40, "Predicted points, 10 Hz (4 s).", range="[1, 1000]")
    k: int = setting(5, "Futures predicted per sample (paper: 5).", range="[1, 100]")
    width: int = setting(256, "Hidden size of every GRU and code (paper: 256; 64: a quick CPU model).",
                         range=f"[4, {MAX_WIDTH}]")
    traj_layers: int = setting(2, "Trajectory encoder GRU layers.", range="[1, 16]")
    decoder_layers: int = setting(3, "Decoder GRU layers (paper: 3).", range="[1, 16]")
    dropout: float = setting(0.2, "Dropout between the decoder's GRU layers (paper: 0.2).",
                             range="[0, 0.95]")
    attention: bool = setting(
        True, "The controller's attention over the map; off: the controller state is the code itself (the "
        "paper's ablation).")
    velocity_prior: bool = setting(
        True, "prior velocity: decoded offsets are residuals over the last observed step; off: over standing "
        "still (the paper's plain offsets).")
    anchors: bool = setting(
        False, "prior velocity or linear: future k starts from the k-th k-means anchor of the training "
        "futures (fit_anchors); off: the paper's head.")
    prior: str = setting(
        "mlp", "What the decoded offsets are residuals over: the K futures of a past-only MLP fitted when "
        "training starts (mlp), the last step (velocity) or a least-squares affine map of the past (linear).",
        choices=PRIORS)
    classes: int = setting(3, "Map labels: 0 background, 1 road, 2 sidewalk.", range="[1, 255]")
    crop: int = setting(120, "Side of each square crop, pixels (0.5 m/px: 60 m).", range="[8, 360]")
    crop_shift: int = setting(40, "Lateral offset of the left/right crops from the straight one, px.",
                              range="[0, 180]")
    crop_back: int = setting(10, "Rows behind the present kept in each crop, px.", range="[0, 180]")
    cnn_channels: tuple[int, ...] = setting(
        (16, 32, 64, 64), "Channels of the 4 conv blocks (3x3, stride 2, ELU).", type=tuple)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Inverse of `asdict`; unknown keys raise ValueError (a checkpoint of another version)."""
        names = {f.name for f in fields(cls)}
        gone = [k for k, v in DELETED.items() if k in d and d[k] != v]
        if gone:
            raise ValueError(f"model config {gone[0]} = {d[gone[0]]}: a setting this version no longer has")
        d = {k: v for k, v in d.items() if k not in DELETED}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}")
        d = LEGACY | dict(d)
        if "cnn_channels" in d:
            d["cnn_channels"] = tuple(d["cnn_channels"])
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    def validate(self) -> None:
        """PredictorError naming the setting (--width, else the field) for a bad value or combination."""
        from predictor.errors import PredictorError

        check(self, PredictorError, ("width",))
        if self.prior == "mlp" and self.anchors:
            raise PredictorError("prior mlp gives K futures of its own: use it with anchors = false")


class ContextEncoder(nn.Module):
    """4 conv blocks (3×3 stride 2 + ELU) and a FC layer, shared by the three crops; codes blended to W."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.classes = cfg.classes
        layers: list[nn.Module] = []
        c_in = cfg.classes
        for c in cfg.cnn_channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.ELU()]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        side = cfg.crop
        for _ in cfg.cnn_channels:
            side = (side + 1) // 2
        self.fc = nn.Sequential(nn.Linear(c_in * side * side, cfg.width), nn.ELU())
        self.blend = nn.Sequential(nn.Linear(3 * cfg.width, cfg.width), nn.ELU())

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """crops (B, 3, S, S) uint8 labels -> context code (B, W); wider crops (the spare column that
        `predictor.data.cut_crops` adds for mirroring) are cut to their first S columns."""
        b, n, s, _ = crops.shape
        crops = crops[..., :s]
        labels = torch.arange(self.classes, device=crops.device, dtype=crops.dtype).view(1, -1, 1, 1)
        x = (crops.reshape(b * n, 1, s, s) == labels).float()  # (B·3, C, S, S) one-hot
        x = self.cnn(x).flatten(1)  # (B·3, c·s'·s')
        codes = self.fc(x).reshape(b, n * self.fc[0].out_features)  # (B, 3·W)
        return self.blend(codes)


class TrajectoryEncoder(nn.Module):
    """GRU over the past; input per step: position / 10 m and step offset × 10 (≈ m/s)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.gru = nn.GRU(4, cfg.width, cfg.traj_layers, batch_first=True)

    def forward(self, past: torch.Tensor) -> torch.Tensor:
        """past (B, T, 2) metres -> code (B, W), the last layer's final state."""
        step = torch.diff(past, dim=1, prepend=past[:, :1])  # (B, T, 2)
        _, h = self.gru(torch.cat([past / 10.0, step * 10.0], dim=-1))
        return h[-1]


class Decoder(nn.Module):
    """L stacked GRUs over the 40 future steps; input every step and initial state of every layer = the code.

    Dropout between layers is "locked" (one mask per sequence, shared by all 40 steps, Gal & Ghahramani):
    the regularisation of nn.GRU's `dropout`, with a (B·K, 1, W) mask instead of a (B·K, 40, W) one.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.steps, self.p = cfg.future_len, cfg.dropout
        self.layers = nn.ModuleList(nn.GRU(cfg.width, cfg.width, batch_first=True)
                                    for _ in range(cfg.decoder_layers))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z (N, W) -> hidden sequence (N, 40, W)."""
        h0 = z.unsqueeze(0)  # (1, N, W)
        x = z.unsqueeze(1).expand(-1, self.steps, -1)  # (N, 40, W)
        for i, gru in enumerate(self.layers):
            if i > 0 and self.training and self.p > 0:
                keep = torch.rand(x.shape[0], 1, x.shape[2], device=x.device) >= self.p
                x = x * keep.to(x.dtype) / (1 - self.p)
            x, _ = gru(x, h0)
        return x


class Predictor(nn.Module):
    """past (B, 20, 2) metres + crops (B, 3, S, S) uint8 -> K futures (B, K, 40, 2) metres."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        w = cfg.width
        self.traj = TrajectoryEncoder(cfg)
        self.context = ContextEncoder(cfg)
        self.controller = nn.GRUCell(w, w)
        self.attend = nn.Linear(w, w)
        self.code = nn.Sequential(nn.Linear(2 * w, w), nn.Tanh())  # [past code, attended context] -> W
        self.decoder = Decoder(cfg)
        self.out = nn.Linear(w, 2)
        self.register_buffer("anchors", torch.zeros(cfg.k, cfg.future_len, 2))  # (K, 40, 2) m; zeros: none
        if cfg.prior not in PRIORS:
            raise ValueError(f"prior must be one of {', '.join(PRIORS)}, got {cfg.prior!r}")
        if cfg.prior == "linear":  # (2·P + 1, 2·T): [past (x, y)…, 1] -> future (x, y)…, metres; set by train
            self.register_buffer("linear", torch.zeros(2 * cfg.past_len + 1, 2 * cfg.future_len))
        if cfg.prior == "mlp" and cfg.anchors:
            raise ValueError("prior mlp gives K futures of its own: use it without anchors")
        if cfg.prior == "mlp":  # fitted by train, then frozen
            self.mlp = MLPBaseline(cfg.past_len, cfg.future_len, cfg.k).requires_grad_(False)
        self.register_buffer("slope", torch.from_numpy(slope_weights(2)).float(),
                             persistent=False)  # (2,), the prior velocity: the last step

    def forward(self, past: torch.Tensor, crops: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        b = past.shape[0]
        p = self.traj(past)  # (B, W)
        c = self.context(crops)  # (B, W)
        h = c
        codes = []
        for _ in range(cfg.k):  # K controller steps; each yields one future's code
            h = self.controller(p, h)
            a = torch.sigmoid(self.attend(h)) * c if cfg.attention else h  # (B, W)
            codes.append(self.code(torch.cat([p, a], dim=-1)))
        z = torch.stack(codes, dim=1).reshape(b * cfg.k, -1)  # (B·K, W), the K futures batched
        y = self.decoder(z)  # (B·K, 40, W)
        with torch.autocast(device_type=y.device.type, enabled=False):
            offsets = self.out(y.float()).reshape(b, cfg.k, cfg.future_len, 2)  # metres per step, float32
            # start from constant velocity: the net learns the change
            if cfg.velocity_prior and cfg.prior == "velocity":
                offsets = offsets + prior_velocity(past.float(), self.slope)[:, None, None, :]
            positions = offsets.cumsum(dim=2)  # (B, K, 40, 2)
            if cfg.prior == "linear":  # start from the least-squares linear predictor instead
                positions = positions + prior_linear(past.float(), self.linear)[:, None]
            elif cfg.prior == "mlp":  # or from the K futures of the past-only MLP
                positions = positions + self.mlp(past.float())
            return positions + self.anchors if cfg.anchors else positions


def prior_velocity(past: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
    """The velocity prior, metres per step: past (B, P, 2), slope (N,) weights -> (B, 2). Two points, weights
    (-1, 1): the last step, past[-1] - past[-2], bit for bit."""
    return (past[:, -len(slope):] * slope[:, None]).sum(1)


def prior_linear(past: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The linear prior: past (B, P, 2) metres, weights (2·P + 1, 2·T) -> (B, T, 2) metres."""
    x = torch.cat([past.flatten(1), torch.ones_like(past[:, 0, :1])], dim=1)  # (B, 2·P + 1)
    return (x @ weights).reshape(len(past), -1, 2)


def with_mirror(past: np.ndarray, futures: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The samples (N, P, 2), (N, T, 2) followed by their left-right mirror images (x -> -x): (2N, ...)."""
    m = np.array([-1, 1], past.dtype)
    return np.concatenate([past, past * m]), np.concatenate([futures, futures * m.astype(futures.dtype)])


def fit_linear_prior(past: np.ndarray, futures: np.ndarray, mirror: bool = True) -> np.ndarray:
    """Least-squares weights (2·P + 1, 2·T) of the future as an affine map of the past (`LinearRegressor`):
    past (N, P, 2), futures (N, T, 2), metres. `mirror`: fitted on the samples and their left-right mirror
    images too, so that the prior of a mirrored sample is the mirror image of its prior."""
    if mirror:
        past, futures = with_mirror(past, futures)
    return LinearRegressor().fit(past, futures).weights.astype(np.float32)


def fit_mlp_prior(model: Predictor, past: np.ndarray, futures: np.ndarray, seed: int = 0,
                  mirror: bool = True) -> None:
    """Fit `model.mlp` (a "mlp" prior model's past-only MLP, `MLPBaseline`: best-of-K on the first future, 20
    epochs of batches of 256) on past (N, P, 2) / futures (N, T, 2), metres, and their left-right mirror
    images (`mirror`), then freeze it: the map network learns residuals over its K futures."""
    if mirror:
        past, futures = with_mirror(past, futures)
    model.mlp.requires_grad_(True)
    model.mlp.fit(past, futures, seed=seed)
    model.mlp.requires_grad_(False)


def base_path(past: np.ndarray, steps: int, velocity_prior: bool,
              linear: np.ndarray | None = None) -> np.ndarray:
    """What the model predicts before it learns anything: past (N, P, 2) -> (N, steps, 2) metres, the linear
    prior (`linear` weights, `fit_linear_prior`), constant velocity (`velocity_prior`: the last step) or
    standing still."""
    if linear is not None:
        x = np.concatenate([past.reshape(len(past), -1), np.ones((len(past), 1), past.dtype)], axis=1)
        return (x @ linear).reshape(len(past), steps, 2).astype(past.dtype)
    if not velocity_prior:
        return np.repeat(past[:, -1:], steps, axis=1)
    v = past[:, -1] - past[:, -2]  # (N, 2) metres per step
    return past[:, -1:] + v[:, None] * np.arange(1, steps + 1, dtype=past.dtype)[None, :, None]


def fit_anchors(past: np.ndarray, futures: np.ndarray, cfg: ModelConfig, seed: int = 0,
                max_samples: int = 20000, mirror: bool = False,
                linear: np.ndarray | None = None) -> np.ndarray:
    """The K anchors: k-means centres of the futures' deviations from `base_path` -> (K, 40, 2) metres.

    past (N, 20, 2), futures (N, 40, 2), metres. Windows whose past is all zero (MANTRA's zeroed KITTI
    windows) carry no motion and are left out. `mirror`: the deviations and their left-right mirror images
    (x -> -x) together, the distribution a model trained with mirroring sees. `linear`: the linear prior's
    weights, the base path of a "linear" prior model. Sorted by final lateral then
    forward position, so a seed gives the same anchors in every process."""
    from sklearn.cluster import KMeans

    moving = np.abs(past).reshape(len(past), -1).sum(1) > 0
    dev = (futures - base_path(past, futures.shape[1], cfg.velocity_prior, linear))[moving]
    if len(dev) < cfg.k:
        raise ValueError(f"fit_anchors: {len(dev)} moving windows, fewer than K = {cfg.k}")
    if len(dev) > max_samples:
        dev = dev[np.random.default_rng(seed).choice(len(dev), max_samples, replace=False)]
    if mirror:
        dev = np.concatenate([dev, dev * np.array([-1, 1], dev.dtype)])
    km = KMeans(cfg.k, n_init=4, random_state=seed).fit(dev.reshape(len(dev), -1).astype(np.float64))
    centres = km.cluster_centers_.reshape(cfg.k, -1, 2)
    order = np.lexsort((centres[:, -1, 1], centres[:, -1, 0]))
    return centres[order].astype(np.float32)


def count_flops(cfg: ModelConfig) -> int:
    """Multiply-add FLOPs (×2) of one forward pass for one sample; training ≈ 3× this."""
    w, k, t = cfg.width, cfg.k, cfg.future_len

    def gru(inp: int, hid: int, layers: int, steps: int) -> int:
        total = 0
        for i in range(layers):
            total += 2 * 3 * ((inp if i == 0 else hid) * hid + hid * hid) * steps
        return total

    flops = gru(4, w, cfg.traj_layers, cfg.past_len)
    side, c_in = cfg.crop, cfg.classes
    for c in cfg.cnn_channels:
        side = (side + 1) // 2
        flops += 3 * 2 * side * side * c * c_in * 9
        c_in = c
    flops += 3 * 2 * c_in * side * side * w + 2 * 3 * w * w
    flops += k * (gru(w, w, 1, 1) + 2 * w * w + 2 * 2 * w * w)  # controller, attention, code
    flops += k * (gru(w, w, cfg.decoder_layers, t) + 2 * w * 2 * t)
    return flops
