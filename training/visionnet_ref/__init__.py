"""PyTorch reference of VisionNet: the networks of SPEC §5, the losses of §6, export to
safetensors (§8), fixtures for the Rust engine's parity tests, and training.

`VisionNet` (and torch with it) is imported on first use, so the torch-free modules
(`splits`, `decode_window`) work where torch is not installed."""

from .config import Config, preset

__all__ = ["Config", "preset", "VisionNet"]


def __getattr__(name: str):
    if name == "VisionNet":
        from .model import VisionNet

        return VisionNet
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
