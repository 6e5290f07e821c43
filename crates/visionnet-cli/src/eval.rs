//! `visionnet eval`: a predictor on a fold's test split.

use anyhow::anyhow;
use indicatif::{ProgressBar, ProgressStyle};
use visionnet_core::baselines::{ConstantVelocity, Linear};
use visionnet_core::evaluate::{
    evaluate_split, list_folds, seen_scenes, split_files, EvalOptions, FoldReport,
};
use visionnet_core::predictor::Predictor;
use visionnet_core::views::ViewAverage;
use visionnet_core::Config;

use std::fmt::Write as _;

use crate::common::{clearance_of, load_model, print_stdout, Failure, InputContext};
use visionnet_core::data::default_data_dir;

/// The folds of the ETH/UCY leave-one-out protocol (data/eth_ucy).
const ETH_UCY_FOLDS: [&str; 5] = ["eth", "hotel", "univ", "zara1", "zara2"];
use crate::{EvalArgs, ModelKind};

pub fn run(args: &EvalArgs) -> Result<(), Failure> {
    let data = match &args.data {
        Some(d) => d.clone(),
        None => default_data_dir().ok_or_else(|| {
            Failure::input(anyhow!(
                "no data folder: pass --data DIR or set VISIONNET_DATA (the project's \
                 data/eth_ucy was not found from the current directory, nor at {})",
                visionnet_core::data::location::PROJECT_DATA
            ))
        })?,
    };
    let split = args.split.folder();
    if !data.join(&args.fold).join(split).is_dir() {
        let folds = list_folds(&data).bad_input()?;
        return Err(Failure::input(anyhow!(
            "{}: no fold `{}` with a {split}/ folder (folds: {})",
            data.display(),
            args.fold,
            if folds.is_empty() {
                "none".to_string()
            } else {
                folds.join(", ")
            }
        )));
    }
    if args.weights.is_some() && args.model != ModelKind::Visionnet {
        return Err(Failure::input(anyhow!(
            "--weights applies to --model visionnet only"
        )));
    }
    let pool = visionnet_core::threads::build_pool(args.threads).bad_input()?;
    let network;
    let (predictor, options, dt): (&dyn Predictor, EvalOptions, f64) = match args.model {
        ModelKind::Visionnet => {
            network = load_model(args.weights.as_deref())?;
            let files = split_files(&data, &args.fold, split).bad_input()?;
            let seen = seen_scenes(network.training(), &files);
            if !seen.is_empty() {
                eprintln!(
                    "visionnet: warning: {} was trained on part of {} (its training metadata \
                     lists the scene's train or val file): this score on {}/{split} is not a \
                     held-out result{}",
                    args.weights
                        .as_ref()
                        .map_or("the built-in model".to_string(), |w| w
                            .display()
                            .to_string()),
                    seen.join(", "),
                    args.fold,
                    if ETH_UCY_FOLDS.contains(&args.fold.as_str()) {
                        format!(
                            "; score the fold's own model with \
                             --weights weights/visionnet-compact-{}.safetensors",
                            args.fold
                        )
                    } else {
                        String::new()
                    }
                );
            }
            let options = EvalOptions::from_config(network.config());
            (&network, options, network.config().dt)
        }
        ModelKind::Cv => (
            &ConstantVelocity,
            EvalOptions::from_config(&Config::compact()),
            Config::compact().dt,
        ),
        ModelKind::Linear => (
            &Linear,
            EvalOptions::from_config(&Config::compact()),
            Config::compact().dt,
        ),
    };

    if args.stride == 0 {
        return Err(Failure::input(anyhow!("--stride must be at least 1")));
    }
    check_modes(args.modes, args.mirror, args.turn_standing)?;
    // The network's own clearance unless the flag says otherwise (for a baseline, none).
    let clearance = clearance_of(args.clearance, options.clearance, dt)?;
    let options = EvalOptions {
        stride: args.stride,
        modes: args.modes,
        clearance,
        ..options
    };
    // With neither view asked for, this is the predictor itself.
    let views = ViewAverage::new(predictor, args.mirror, args.turn_standing, dt)
        .map_err(|_| turn_standing_error(args.turn_standing))?;
    let predictor: &dyn Predictor = &views;

    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} windows ({eta})")
            .map_err(anyhow::Error::from)?
            .progress_chars("=> "),
    );
    bar.set_message(format!("{} on {}", predictor.name(), args.fold));
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let report =
        pool.install(|| evaluate_split(predictor, &data, &args.fold, split, &options, &progress));
    bar.finish_and_clear();
    let report = report.bad_input()?;
    let text = if args.json {
        let mut t = serde_json::to_string_pretty(&report).map_err(anyhow::Error::from)?;
        t.push('\n');
        t
    } else {
        table(&report)
    };
    print_stdout(&text)
}

fn table(report: &FoldReport) -> String {
    let mut out = String::new();
    let apart = match (report.clearance, report.clearance_holds_below) {
        (Some(c), Some(v)) => format!(
            ", predictions kept {c} m apart (targets slower than {v} m/s holding their place)"
        ),
        (Some(c), None) => format!(", predictions kept {c} m apart"),
        (None, _) => String::new(),
    };
    let _ = writeln!(
        out,
        "{} on {}/{}{apart}",
        report.predictor, report.fold, report.split
    );
    let k = report.overall.modes;
    let _ = writeln!(
        out,
        "{:<24} {:>8} {:>8} {:>8} {:>8} {:>10} {:>9} {:>9} {:>7} {:>7} {:>7}",
        "file",
        "windows",
        "targets",
        "ADE",
        "FDE",
        "MSE",
        format!("minADE{k}"),
        format!("minFDE{k}"),
        "NLL",
        "Col-I%",
        "Col-II%"
    );
    let mut row = |r: &visionnet_core::evaluate::FileReport| {
        let mse = r.mse.map_or("-".to_string(), |m| format!("{m:.3e}"));
        let nll = r.nll.map_or("-".to_string(), |m| format!("{m:.3}"));
        let _ = writeln!(
            out,
            "{:<24} {:>8} {:>8} {:>8.3} {:>8.3} {:>10} {:>9.3} {:>9.3} {:>7} {:>7.2} {:>7.2}",
            r.file,
            r.windows,
            r.targets,
            r.ade,
            r.fde,
            mse,
            r.min_ade,
            r.min_fde,
            nll,
            100.0 * r.col_pred,
            100.0 * r.col_gt
        );
    };
    for r in &report.files {
        row(r);
    }
    row(&report.overall);
    out
}

/// An error unless `modes` is at least 1, and at most 1 with a test-time view (the views
/// average positions, so there are no maps to decode several futures from).
pub fn check_modes(modes: usize, mirror: bool, turn_standing: Option<f64>) -> Result<(), Failure> {
    if modes == 0 {
        return Err(Failure::input(anyhow!("--modes 0: must be at least 1")));
    }
    if modes > 1 && (mirror || turn_standing.is_some()) {
        return Err(Failure::input(anyhow!(
            "--modes {modes} cannot be combined with --mirror or --turn-standing: the views              average positions, not maps, so several futures are decoded from one pass only              (drop the views, or use --modes 1)"
        )));
    }
    Ok(())
}

/// The error for a `--turn-standing` that is not a positive speed (the only setting of the
/// views that can be wrong).
pub fn turn_standing_error(speed: Option<f64>) -> Failure {
    Failure::input(anyhow!(
        "--turn-standing {}: the speed must be a positive number of m/s",
        speed.unwrap_or(f64::NAN)
    ))
}
