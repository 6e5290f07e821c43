//! # visionnet-core
//!
//! The VisionNet engine (Zhu, Qian, Ren and Xia, "VisionNet: A Drivable-space-based
//! Interactive Motion Prediction Network for Autonomous Driving"), following the model
//! contract in `docs/SPEC.md`:
//!
//! | paper | module |
//! |---|---|
//! | tracks, windows (§1) | [`data`] |
//! | motion states, Eq. 5-7 (§2) | [`kinematics`] |
//! | target frame and grid, Eq. 1-2 (§3) | [`frame`] |
//! | OGM, B-DIS, N-DIS (§4) | [`raster`] |
//! | per-target network inputs | [`scene`], [`inputs`] |
//! | conv, transposed conv, linear, max over agents | [`kernels`] |
//! | K-nets, encoders, decoders | [`layers`] |
//! | what a predictor is and returns | [`predictor`] |
//! | interaction network, Eq. 14-18 | [`interaction`] |
//! | prediction network, Eq. 19-21 | [`prediction`] |
//! | both together | [`model`] |
//! | losses, Eq. 22-24 and `L_ce` (§6) | [`loss`] |
//! | decoding to positions (§7) | [`decode`] |
//! | people standing still, by constant velocity | [`standing`] |
//! | the decoded positions mixed with constant velocity, step by step and by crowd | [`cv_blend`] |
//! | several futures with probabilities | [`modes`] |
//! | ADE / FDE / MSE and baselines (§7) | [`metrics`], [`baselines`] |
//! | evaluation of a fold | [`evaluate`] |
//! | safetensors weights (§8) | [`weights`] |
//!
//! The crate knows nothing of command lines or Python; `visionnet-cli` and `visionnet-py`
//! are thin layers over it.
//!
//! The documentation of public items links to the private ones that do their work (the
//! kernels behind a layer, the pass behind an equation), for a reader of the engine:
//! `cargo doc --document-private-items` renders those links.
#![allow(rustdoc::private_intra_doc_links)]

pub mod baselines;
pub mod collisions;
pub mod config;
pub mod cv_blend;
pub mod data;
pub mod decode;
pub mod error;
pub mod evaluate;
pub mod frame;
pub mod inputs;
pub mod interaction;
pub mod kernels;
pub mod kinematics;
pub mod layers;
pub mod loss;
pub mod mask;
pub mod metrics;
pub mod model;
pub mod modes;
pub mod prediction;
pub mod predictor;
pub mod prior;
pub mod profile;
pub mod raster;
pub mod scene;
pub mod separation;
pub mod standing;
pub mod threads;
pub mod views;
pub mod weights;

pub use config::Config;
pub use error::{Error, Result};
