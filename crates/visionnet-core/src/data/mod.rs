//! Tracks files and the window protocol of SPEC §1.
//!
//! [`tracks`] reads a tracks file (CSV with a header, or the ETH/UCY whitespace format) into
//! sorted [`Tracks`], either whole or streamed keeping only the frames a prediction needs
//! ([`read_frames`]); [`agent_id`] is what names an agent; [`resample`](mod@resample) brings a file recorded
//! at another rate to the model's step; [`windows`](mod@windows) cuts tracks into the 20-frame windows of
//! the Social-GAN protocol, or into the observation of the last `T_obs` frames at predict
//! time, each agent's as an [`AgentHistory`] ([`history`]); [`location`] finds the ETH/UCY folds
//! shipped with the project.

pub mod agent_id;
pub mod history;
pub mod location;
pub mod resample;
pub mod tracks;
pub mod windows;

pub use agent_id::AgentId;
pub use history::AgentHistory;
pub use location::default_data_dir;
pub use resample::{resample, Clock, Resampled};
pub use tracks::{
    most_common_step, parse_tracks, read_frames, read_frames_path, read_tracks, read_tracks_path,
    FrameCollector, FrameSpan, StreamStats, TrackPoint, TrackRows, Tracks, MAX_ABS_COORDINATE,
    MAX_ABS_ID, MAX_LINE_BYTES, MAX_WIDTH,
};
pub use windows::{observation, windows, Observation, Window};
