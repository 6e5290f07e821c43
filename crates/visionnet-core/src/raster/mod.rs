//! Rasters of SPEC §4: OGM, B-DIS and normalised N-DIS, all float32 in [0, 1].
