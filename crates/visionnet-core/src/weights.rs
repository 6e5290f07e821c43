//! Loading safetensors weights exported by the PyTorch reference (SPEC §8).
