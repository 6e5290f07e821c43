"""PyTorch reference of VisionNet: the networks of SPEC §5, the losses of §6, export to
safetensors (§8), fixtures for the Rust engine's parity tests, and training."""

from .config import Config, preset
from .model import VisionNet

__all__ = ["Config", "preset", "VisionNet"]
