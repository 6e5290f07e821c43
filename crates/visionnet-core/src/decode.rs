//! Decoding predicted OGM logits into positions (SPEC §7).
