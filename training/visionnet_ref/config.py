"""Hyper-parameters of SPEC §8; field for field the Rust `Config`."""

from __future__ import annotations

import dataclasses
import json

FORMAT_VERSION = 9  # 2: `decode_centre` (files of version 1 decode at the argmax);
# 3: `future_frame`, `future_anchor` (files before it predict in the target frame);
# 4: `cv_prior` (files before it add no prior to the logits);
# 5: `standing_speed` (files before it decode every target from its maps);
# 6: `cv_blend` (files before it use the decoded positions unmixed);
# 7: `clearance` (files before it leave the predictions where they are decoded);
# 8: `clearance_holds_standing` (files before it push every target alike);
# 9: `cv_blend_crowd`, `cv_blend_radius` (files before it mix every target by `cv_blend`)


@dataclasses.dataclass
class Config:
    preset: str = "compact"
    t_obs: int = 8
    t_pred: int = 20
    dt: float = 0.4
    grid: int = 64
    extent_m: float = 16.0
    anchor: float = 0.25
    width: float = 0.5
    enc_width: int = 16
    dec_widths: tuple[int, int, int] = (16, 32, 64)
    use_basic_dis: bool = True
    use_noise_dis: bool = True
    alpha: float = 1.0
    beta: float = 0.1
    lambda_ce: float = 1.0
    decode_window: int = 7
    # Where the decoder's window is centred: "argmax" (SPEC §7 as written, and what version 1
    # files without the key get) or "mean" (on its own expectation; docs/DESIGN.md).
    decode_centre: str = "mean"
    # The frame of the predicted maps: "target" (SPEC §3, what files before version 3 get) or
    # "constant_velocity" (step t's map moved on by t times the last observed step, so a map
    # peaked on its origin is the constant-velocity prediction; docs/DESIGN.md).
    future_frame: str = "target"
    # Fraction of the predicted maps' grid behind their origin (None: `anchor`).
    future_anchor: float | None = None
    # The constant-velocity prior on the logits (None: none): the growth g in metres per future
    # step of a Gaussian log-density centred where constant velocity puts the target,
    # sigma_t^2 = (g t)^2 + c^2 / 4 (`model.cv_log_prior`; docs/DESIGN.md).
    cv_prior: float | None = None
    # Targets slower than this many m/s at their last observed step are predicted by constant
    # velocity, not decoded from their maps (None: none). A decoding setting, chosen on val by
    # `visionnet_ref.standing`; the network and its losses do not see it.
    standing_speed: float | None = None
    # The decoded positions' share at each future step, constant velocity taking the rest
    # (None: unmixed). A decoding setting, chosen on val by `visionnet_ref.cv_blend`.
    cv_blend: list[float] | None = None
    # `cv_blend`'s rows for targets with 1, 2, ... others within `cv_blend_radius` m (the last
    # row: that many or more), chosen on val with it by `visionnet_ref.cv_blend --crowd-radius`.
    cv_blend_crowd: list[list[float]] | None = None
    cv_blend_radius: float | None = None
    # The distance in metres the predictions of two targets of one scene are pushed apart to
    # (None: left as decoded). A decoding setting, chosen on val by `visionnet_ref.clearance`.
    clearance: float | None = None
    # Under `clearance`, targets standing still under `standing_speed` hold their place and a
    # moving target makes the whole room (False: every target gives way alike).
    clearance_holds_standing: bool = False

    @property
    def t_future(self) -> int:
        return self.t_pred - self.t_obs

    @property
    def has_interaction(self) -> bool:
        return self.use_basic_dis or self.use_noise_dis

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        d["dec_widths"] = list(d["dec_widths"])
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> Config:
        d = json.loads(text)
        d["dec_widths"] = tuple(d["dec_widths"])
        d.setdefault("decode_centre", "argmax")
        d.setdefault("future_frame", "target")
        d.setdefault("future_anchor", None)
        d.setdefault("cv_prior", None)
        d.setdefault("standing_speed", None)
        d.setdefault("cv_blend", None)
        d.setdefault("cv_blend_crowd", None)
        d.setdefault("cv_blend_radius", None)
        d.setdefault("clearance", None)
        d.setdefault("clearance_holds_standing", False)
        return cls(**d)


def preset(name: str, **overrides) -> Config:
    """The `paper` (128 cells, 20 m, C = 32) or `compact` (64 cells, 16 m, C = 16) preset."""
    if name == "compact":
        cfg = Config()
    elif name == "paper":
        cfg = Config(preset="paper", grid=128, extent_m=20.0, enc_width=32)
    else:
        raise ValueError(f"unknown preset {name!r} (expected 'paper' or 'compact')")
    return dataclasses.replace(cfg, **overrides)
