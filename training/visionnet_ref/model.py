"""The networks of SPEC §5 (paper Eq. 14-21). Module names are the weights-file contract:
the Rust engine loads tensors by these `state_dict` keys.

Inputs for a batch of N targets and P (target, agent) pairs, each drawn in the target's frame:
  ogm        [N, T_obs, H, W]   observed OGM of each target
  features   [P, T_obs, 6]      (x/E, y/E, v, a, cos θ, sin θ) of each pair's agent
  basic_dis  [P, T_obs, H, W]   B-DIS of each pair's agent
  noise_dis  [P, T_obs, H, W]   normalised N-DIS of each pair's agent
  pair_target [P] int64         target index of each pair
  self_pair  [N] int64          pair row of each target itself
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import Config

DN_FLOOR = 1e-6


class KNet(nn.Module):
    """K_b, K'_n or C_n: Linear(6 T_obs -> 2 T_obs (H/4)(W/4)), ReLU, ConvT(4,2,T_obs/2), ReLU,
    ConvT(4,2,T_obs); the output activation is applied by the caller."""

    def __init__(self, cfg: Config):
        super().__init__()
        t, g = cfg.t_obs, cfg.grid
        self.t_obs, self.quarter = t, g // 4
        self.fc = nn.Linear(6 * t, 2 * t * self.quarter * self.quarter)
        self.deconv1 = nn.ConvTranspose2d(2 * t, t // 2, 4, 2, 1)
        self.deconv2 = nn.ConvTranspose2d(t // 2, t, 4, 2, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc(features.flatten(1)))
        x = x.view(-1, 2 * self.t_obs, self.quarter, self.quarter)
        return self.deconv2(F.relu(self.deconv1(x)))


class BasicBlock(nn.Module):
    """ResNet-18 block with a 1x1 conv + BN shortcut."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut_conv = nn.Conv2d(cin, cout, 1, stride, 0, bias=False)
        self.shortcut_bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut_bn(self.shortcut_conv(x)))


class Encoder(nn.Module):
    """Encode_k / Encode_p / Encode_c: stem Conv(3,2,C)-BN-ReLU, BasicBlock(C->2C, s2),
    BasicBlock(2C->4C, s2). Output 4C x H/8 x W/8."""

    def __init__(self, cin: int, width: int):
        super().__init__()
        self.stem_conv = nn.Conv2d(cin, width, 3, 2, 1, bias=False)
        self.stem_bn = nn.BatchNorm2d(width)
        self.block1 = BasicBlock(width, 2 * width, 2)
        self.block2 = BasicBlock(2 * width, 4 * width, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.stem_bn(self.stem_conv(x)))
        return self.block2(self.block1(x))


class Decoder(nn.Module):
    """Decode_k / Decode_p: ConvT(4,2,w0), ReLU, ConvT(4,2,w1), ReLU, ConvT(4,2,w2), ReLU,
    Conv(3,1,T). Returns logits; the sigmoid is the caller's."""

    def __init__(self, cin: int, widths: tuple[int, int, int], cout: int):
        super().__init__()
        w0, w1, w2 = widths
        self.deconv1 = nn.ConvTranspose2d(cin, w0, 4, 2, 1)
        self.deconv2 = nn.ConvTranspose2d(w0, w1, 4, 2, 1)
        self.deconv3 = nn.ConvTranspose2d(w1, w2, 4, 2, 1)
        self.conv_out = nn.Conv2d(w2, cout, 3, 1, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        z = F.relu(self.deconv1(z))
        z = F.relu(self.deconv2(z))
        z = F.relu(self.deconv3(z))
        return self.conv_out(z)


class InteractionNetwork(nn.Module):
    """Eq. 14-18: per-pair driving spaces Dr, max fusion M per target, GDAS D = Decode_k(Encode_k(M))."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        t = cfg.t_obs
        if cfg.use_basic_dis:
            self.k_b = KNet(cfg)
        if cfg.use_noise_dis:
            self.k_n = KNet(cfg)
            self.c_n = KNet(cfg)
        self.h = nn.Conv2d(t, t, 3, 1, 1, groups=t)
        self.c_p = nn.Conv2d(t, t, 3, 1, 1)
        self.encode_k = Encoder(t, cfg.enc_width)
        self.decode_k = Decoder(4 * cfg.enc_width, cfg.dec_widths, cfg.t_future)

    def driving_spaces(self, features, basic_dis, noise_dis) -> torch.Tensor:
        """Eq. 14: Dr = h(K_b ⊙ DB + K'_n ⊙ max(DN, 1e-6)^C_n)."""
        dr = 0.0
        if self.cfg.use_basic_dis:
            dr = dr + torch.sigmoid(self.k_b(features)) * basic_dis
        if self.cfg.use_noise_dis:
            exponent = F.softplus(self.c_n(features))
            dr = dr + torch.sigmoid(self.k_n(features)) * noise_dis.clamp_min(DN_FLOOR).pow(exponent)
        return self.h(dr)

    def forward(self, features, basic_dis, noise_dis, pair_target, num_targets: int):
        dr = self.driving_spaces(features, basic_dis, noise_dis)
        fused = F.relu(self.c_p(dr))
        # Eq. 16: max over the agents of each target; ReLU output >= 0, so 0 is the identity.
        m = fused.new_zeros((num_targets,) + fused.shape[1:])
        index = pair_target.view(-1, 1, 1, 1).expand_as(fused)
        m = m.scatter_reduce(0, index, fused, reduce="amax", include_self=True)
        return torch.sigmoid(self.decode_k(self.encode_k(m)))


class MaskNet(nn.Module):
    """f_c of Eq. 19: Conv(3,1,T_pred), ReLU, Conv(3,1,T), sigmoid."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.conv1 = nn.Conv2d(cfg.t_obs, cfg.t_pred, 3, 1, 1)
        self.conv2 = nn.Conv2d(cfg.t_pred, cfg.t_future, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.conv2(F.relu(self.conv1(x))))


class PredictionNetwork(nn.Module):
    """Eq. 19-21: M_c = f_c(1-DB_i) + f_c(1-DN_i); z = [Encode_p(O_i), Encode_c(M_c ⊙ D)];
    logits = Decode_p(z)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        c = cfg.enc_width
        self.encode_p = Encoder(cfg.t_obs, c)
        if cfg.has_interaction:
            self.f_c = MaskNet(cfg)
            self.encode_c = Encoder(cfg.t_future, c)
        zc = 8 * c if cfg.has_interaction else 4 * c
        self.decode_p = Decoder(zc, cfg.dec_widths, cfg.t_future)

    def mask(self, self_basic_dis, self_noise_dis) -> torch.Tensor:
        m = 0.0
        if self.cfg.use_basic_dis:
            m = m + self.f_c(1.0 - self_basic_dis)
        if self.cfg.use_noise_dis:
            m = m + self.f_c(1.0 - self_noise_dis)
        return m

    def forward(self, ogm, gdas=None, mask=None) -> torch.Tensor:
        z = self.encode_p(ogm)
        if self.cfg.has_interaction:
            z = torch.cat([z, self.encode_c(mask * gdas)], dim=1)
        return self.decode_p(z)


def cv_log_prior(self_features: torch.Tensor, cfg: Config) -> torch.Tensor:
    """The constant-velocity prior added to the logits (config `cv_prior`; the engine's
    `prior.rs`): `-|cell - t s|^2 / (2 sigma_t^2)`, `sigma_t^2 = (g t)^2 + c^2 / 4`, with `s` each
    target's last observed step in its frame, read from its own pair's features at `T - 1`
    (`-(x, y) E`). `self_features` [N, T_obs, 6] -> [N, T, H, W]. Computed in float64 and
    rounded once, as the engine does."""
    g, e, size = cfg.cv_prior, cfg.extent_m, cfg.grid
    c = e / size
    anchor = cfg.anchor if cfg.future_anchor is None else cfg.future_anchor
    s = -self_features[:, cfg.t_obs - 2, :2].detach().double() * e  # [N, 2]
    t = torch.arange(1, cfg.t_future + 1, dtype=torch.float64)  # [T]
    inv = 1.0 / (2.0 * ((g * t) ** 2 + 0.25 * c * c))  # [T]
    centres = (torch.arange(size, dtype=torch.float64) + 0.5) * c
    rows = -anchor * e + centres  # local x of each row
    cols = -0.5 * e + centres  # local y of each column
    dx = (rows[None, None, :] - t[None, :, None] * s[:, None, 0:1]) ** 2 * inv[None, :, None]  # [N, T, H]
    dy = (cols[None, None, :] - t[None, :, None] * s[:, None, 1:2]) ** 2 * inv[None, :, None]  # [N, T, W]
    return -(dx[..., :, None] + dy[..., None, :]).to(self_features.dtype)


class VisionNet(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        if cfg.has_interaction:
            self.interaction = InteractionNetwork(cfg)
        self.prediction = PredictionNetwork(cfg)

    def forward(self, ogm, features, basic_dis, noise_dis, pair_target, self_pair) -> dict:
        """Returns `logits` and `ogm` (= sigmoid(logits)) [N, T, H, W], and, with an
        interaction network, `gdas` D and `mask` M_c [N, T, H, W]."""
        out = {}
        if self.cfg.has_interaction:
            n = ogm.shape[0]
            gdas = self.interaction(features, basic_dis, noise_dis, pair_target, n)
            mask = self.prediction.mask(basic_dis[self_pair], noise_dis[self_pair])
            logits = self.prediction(ogm, gdas, mask)
            out["gdas"], out["mask"] = gdas, mask
        else:
            logits = self.prediction(ogm)
        if self.cfg.cv_prior is not None:
            logits = logits + cv_log_prior(features[self_pair], self.cfg)
        out["logits"] = logits
        out["ogm"] = torch.sigmoid(logits)
        return out
