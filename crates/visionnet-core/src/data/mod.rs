//! Tracks files and the window protocol of SPEC §1.
//!
//! [`tracks`] reads a tracks file (CSV with a header, or the ETH/UCY whitespace format) into
//! sorted [`Tracks`]; [`windows`] cuts them into the 20-frame windows of the Social-GAN
//! protocol, or into the observation of the last `T_obs` frames at predict time.

pub mod tracks;
pub mod windows;

pub use tracks::{parse_tracks, read_tracks, read_tracks_path, TrackPoint, Tracks};
pub use windows::{observation, windows, Observation, Window};
