//! `visionnet`: command-line front of the VisionNet engine. It parses, calls
//! `visionnet-core`, and prints; every idea of the model lives in the core crate.

/// mimalloc, keeping freed pages for the next forward pass (`visionnet_alloc`; docs/DESIGN.md,
/// *Batching and memory*).
#[global_allocator]
static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;

mod common;
mod eval;
mod info;
mod maps;
mod predict;
mod render;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

use common::Failure;

const AFTER_HELP: &str = "\
Exit codes:
  0  success
  1  failure while running (writing output, internal error)
  2  bad input or usage: an unreadable or malformed tracks file (`FILE:LINE: COLUMN: what
     was wrong`), weights file (naming the tensor or metadata key), or option

Tracks are streamed: `predict` keeps only the observed frames in memory, whatever the size
of the file (a file read with --fps, or with a `timestamp` column, is kept whole). Coordinates must be finite with |x|, |y| <= 1e7 m. Agents not seen in all
observed frames are skipped with a note on stderr. With --out, a failed run leaves FILE as it
was.

Time: the model observes 8 steps (3.2 s) and predicts 12 (4.8 s) of 0.4 s (2.5 Hz). Without
--fps, consecutive frame ids are taken as 0.4 s apart; --fps F (or a `timestamp` column in
seconds) resamples the input to that step.

Kernels: the highest instruction-set level the CPU supports (avx512, avx2, portable), or a
lower one named by VISIONNET_ISA; `visionnet info` names the level in use. Outputs agree
across levels to the parity tolerances, and are identical at any thread count.

Weights: without --weights the built-in `visionnet-compact` weights are used
(weights/visionnet-compact.safetensors, compiled into this binary): the general model,
trained on the distinct train files of all ETH/UCY folds and selected on their val files;
`visionnet info` shows its training metadata (how long it was trained, its val ADE/FDE).
It has seen the train part of every ETH/UCY scene, so score a fold with that fold's own
weights (--weights weights/visionnet-compact-<fold>.safetensors) where they exist.";

/// VisionNet motion prediction: turn observed tracks into occupancy grid maps and
/// predict the next positions of every agent.
#[derive(Parser, Debug)]
#[command(name = "visionnet", version, about, after_help = AFTER_HELP)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Evaluate a predictor on a fold (test split by default; Social-GAN windows): ADE/FDE/MSE,
    /// min-ADE/min-FDE over --modes K, NLL under the maps, TrajNet++ collision rates.
    #[command(after_help = AFTER_HELP)]
    Eval(EvalArgs),
    /// Predict the next positions of every agent seen in the last observed frames.
    #[command(after_help = AFTER_HELP)]
    Predict(PredictArgs),
    /// Show a weights file: preset, config, parameter counts, training metadata.
    #[command(after_help = AFTER_HELP)]
    Info(InfoArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModelKind {
    /// The network (built-in weights unless --weights).
    Visionnet,
    /// Constant velocity: the last observed step repeated.
    Cv,
    /// x and y each fitted by least squares against time, extrapolated.
    Linear,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Data folder holding one folder per fold, each with test/ tracks files. Default:
    /// $VISIONNET_DATA, else the ETH/UCY folds shipped in the project's data/eth_ucy.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Fold to evaluate (a folder of DIR, e.g. eth, hotel, univ, zara1, zara2).
    #[arg(long)]
    pub fold: String,
    /// Predictor.
    #[arg(long, value_enum, default_value = "visionnet")]
    pub model: ModelKind,
    /// Weights file for --model visionnet (default: the built-in weights).
    #[arg(long, value_name = "W")]
    pub weights: Option<PathBuf>,
    /// Split of the fold to score: test (the protocol of the paper's Table I), val or train.
    #[arg(long, value_enum, default_value = "test")]
    pub split: Split,
    /// Window stride in frames (the protocol: 1; larger strides score a subset, faster).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub stride: usize,
    /// Also predict the scene mirrored (y -> -y) and average the two predictions, the
    /// mirrored one mirrored back: a test-time ensemble of the same weights, twice the work.
    #[arg(long)]
    pub mirror: bool,
    /// Targets whose last observed speed is below SPEED m/s (standing still: their frame's
    /// heading is jitter) are also predicted with their frame turned by 90, 180 and 270
    /// degrees, and the four predictions averaged (with --mirror, eight). E.g. 0.1.
    #[arg(long, value_name = "SPEED")]
    pub turn_standing: Option<f64>,
    /// Score min-ADE / min-FDE (minADE_K, minFDE_K) over K modes per target, decoded from
    /// the predicted maps (docs/modes.md; K = 20 is the literature's best-of-20). The baselines
    /// have one mode. Not with --mirror or --turn-standing (the views average positions, not
    /// maps), except K = 1.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub modes: usize,
    /// Keep every two predicted paths of a window at least M metres apart, at each step and
    /// half-way between steps (docs/DESIGN.md, "Keeping the predictions apart"); 0: leave
    /// them as predicted. Default: the weights file's `clearance` for the network (`visionnet
    /// info` shows it; with `clearance_holds_standing`, people standing still hold their
    /// place, also at M), none for the baselines; given, it applies to either.
    #[arg(long, value_name = "M")]
    pub clearance: Option<f64>,
    /// Print the report as JSON on stdout (keys under `overall` and per file: ade, fde, mse,
    /// modes, min_ade, min_fde, nll, nll_outside, col_pred, col_gt; `clearance` and
    /// `clearance_holds_below` at the top).
    #[arg(long)]
    pub json: bool,
    /// Worker threads (default: $RAYON_NUM_THREADS, else all CPUs).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Split {
    Test,
    Val,
    Train,
}

impl Split {
    pub fn folder(self) -> &'static str {
        match self {
            Split::Test => "test",
            Split::Val => "val",
            Split::Train => "train",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Csv,
    Json,
}

#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    /// Tracks file: CSV with header `frame,agent_id,x,y[,width][,type][,timestamp]` (any
    /// order), or ETH/UCY `frame ped x y` (whitespace); `-` reads standard input. Agent ids
    /// are any token (`ped_1`, a UUID, `12`).
    #[arg(value_name = "TRACKS")]
    pub tracks: PathBuf,
    /// Observe the T_obs frames ending at this frame id (default: the last T_obs frames).
    #[arg(long, value_name = "FRAME")]
    pub at: Option<i64>,
    /// Weights file (default: the built-in weights).
    #[arg(long, value_name = "W")]
    pub weights: Option<PathBuf>,
    /// Output format: CSV rows `frame,agent_id,x,y` (and `timestamp` when the input has
    /// one; with --modes, `frame,agent_id,mode,probability,x,y`), or JSON.
    #[arg(long, value_enum, default_value = "csv")]
    pub format: Format,
    /// Write to FILE (atomically: a temporary file in the same folder, then renamed)
    /// instead of standard output.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Worker threads (default: $RAYON_NUM_THREADS, else all CPUs).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Frames per second of the input: frame ids count frames at FPS Hz (ETH/UCY: 25, its
    /// ids stepping by 10). Every agent's track is resampled to the model's step of 0.4 s
    /// (every k-th frame when FPS * 0.4 is a whole number k, linear interpolation between
    /// the two nearest rows otherwise; a note on stderr says which), and the predictions come
    /// out at that step with frame ids on the input's clock. A file whose rows are further
    /// apart than 0.4 s is refused. Without --fps, consecutive frame ids are taken as 0.4 s
    /// apart, unless the file has a `timestamp` column (seconds), which is resampled the same
    /// way.
    #[arg(long, value_name = "FPS")]
    pub fps: Option<f64>,
    /// Also predict the scene mirrored (y -> -y) and average the two predictions, the
    /// mirrored one mirrored back (as `eval --mirror`; twice the work). --render draws the
    /// averaged positions over the maps of the direct pass.
    #[arg(long)]
    pub mirror: bool,
    /// Average standing targets (last observed speed below SPEED m/s) over four turns of
    /// their frame, as `eval --turn-standing`.
    #[arg(long, value_name = "SPEED")]
    pub turn_standing: Option<f64>,
    /// K futures per agent, each a path of 12 steps with a probability (the K sum to 1),
    /// decoded from the predicted maps: the endpoints spread over the last step's map (its
    /// weighted k-medians), most probable first, mode 1 the single prediction (docs/modes.md). CSV
    /// gains `mode` and `probability` columns, JSON a `modes` list per agent. Not with --mirror
    /// or --turn-standing, except K = 1.
    #[arg(long, value_name = "K")]
    pub modes: Option<usize>,
    /// Keep every two predicted paths at least M metres apart, at each step and half-way
    /// between steps (docs/DESIGN.md, "Keeping the predictions apart"); 0: leave them as
    /// decoded. Default: the weights file's `clearance` (`visionnet info` shows it); people
    /// standing still hold their place where the file says `clearance_holds_standing`.
    #[arg(long, value_name = "M")]
    pub clearance: Option<f64>,
    /// Write every agent's predicted OGMs to FILE (safetensors): `probability` [N, T, H, W],
    /// the softmax of each step's map (sums to 1 per map), with each map's world placement
    /// (origin, heading, cell size) in the metadata (docs/modes.md).
    #[arg(long, value_name = "FILE")]
    pub maps: Option<PathBuf>,
    /// Write one labelled PNG per target into DIR (`agent_<id>.png`): the scene in metres in
    /// the target's frame with a legend, the predicted OGMs every other step, the filtered
    /// GDAS M_c*D, and the ground truth when the file holds the future frames (--at).
    #[arg(long, value_name = "DIR")]
    pub render: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Weights file (default: the built-in weights).
    #[arg(value_name = "WEIGHTS")]
    pub weights: Option<PathBuf>,
    /// Print as JSON.
    #[arg(long)]
    pub json: bool,
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Eval(args) => eval::run(&args),
        Command::Predict(args) => predict::run(&args),
        Command::Info(args) => info::run(&args),
    }
}

/// The error and its causes on one line, leaving out a cause its parent already quotes
/// (core errors print their source inline).
fn message(error: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in error.chain() {
        let part = cause.to_string();
        if !text.contains(&part) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&part);
        }
    }
    text
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = visionnet_core::kernels::isa::requested() {
        eprintln!("visionnet: error: {e}");
        return ExitCode::from(2);
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("visionnet: error: {}", message(&failure.error));
            ExitCode::from(failure.code)
        }
    }
}
