//! Evaluation under the Social-GAN window protocol: ADE/FDE/MSE of a predictor on a fold, and
//! min-ADE/min-FDE over `K` modes, the NLL of the true positions under the maps and
//! TrajNet++'s collision rates ([`crate::metrics`], [`crate::collisions`]).
//!
//! A data folder holds one folder per fold; a fold's `test/` (and `train/`, `val/`) hold
//! tracks files. Every file is cut into windows of `t_pred` frames at stride 1 (SPEC §1); the
//! predictor sees the first `t_obs` positions of every agent of a window and predicts the rest
//! for each of them as a target. Errors are pooled over all targets of the fold. ADE, FDE and
//! the collision rates are of the single prediction (mode 1); min-ADE and min-FDE of the
//! `modes` best futures ([`crate::modes::prediction_modes`]: one for a predictor without
//! logits); the NLL of the logits, where the predictor gives them.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use crate::collisions::window_collisions;
use crate::config::Config;
use crate::data::AgentHistory;
use crate::data::{read_tracks_path, windows};
use crate::error::{Error, Result};
use crate::frame::Grid;
use crate::metrics::{nll_at, ErrorSums};
use crate::modes::prediction_modes;
use crate::predictor::Predictor;
use crate::scene::build_ground_truth;
use crate::separation::Clearance;

/// Protocol settings of an evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    pub t_obs: usize,
    pub t_pred: usize,
    /// Window stride in frames (the protocol: 1).
    pub stride: usize,
    /// Agent width when a file gives none.
    pub default_width: f64,
    /// Modes per target for min-ADE / min-FDE (at least 1; 1: the single prediction).
    pub modes: usize,
    /// Each window's predictions kept this many metres apart before they are scored
    /// ([`crate::separation::Clearance`]; `None`: as predicted). A model's own `clearance`
    /// and `clearance_holds_standing`.
    pub clearance: Option<Clearance>,
}

impl EvalOptions {
    /// The protocol for a model config (stride 1).
    pub fn from_config(config: &Config) -> Self {
        Self {
            t_obs: config.t_obs,
            t_pred: config.t_pred,
            stride: 1,
            default_width: config.width,
            modes: 1,
            clearance: Clearance::of_config(config),
        }
    }
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self::from_config(&Config::compact())
    }
}

/// Metrics of one file (or of a whole fold).
#[derive(Debug, Clone, Serialize)]
pub struct FileReport {
    /// File name (or `all`).
    pub file: String,
    pub windows: usize,
    pub targets: usize,
    pub ade: f64,
    pub fde: f64,
    /// `None` when the predictor gives no maps.
    pub mse: Option<f64>,
    /// Modes per target behind `min_ade` and `min_fde`.
    pub modes: usize,
    /// Mean over targets of the lowest ADE among the target's modes.
    pub min_ade: f64,
    /// Mean over targets of the lowest FDE among the target's modes.
    pub min_fde: f64,
    /// Mean NLL (nats) of the true positions under the maps, density per square metre;
    /// `None` when the predictor gives no logits.
    pub nll: Option<f64>,
    /// Fraction of the NLL's positions outside the grid (scored at the floor).
    pub nll_outside: Option<f64>,
    /// Col-I: fraction of targets whose prediction collides with another agent's prediction.
    pub col_pred: f64,
    /// Col-II: fraction of targets whose prediction collides with another agent's true path.
    pub col_gt: f64,
}

/// Metrics of a predictor on a fold's split.
#[derive(Debug, Clone, Serialize)]
pub struct FoldReport {
    pub predictor: String,
    pub fold: String,
    pub split: String,
    /// The distance the predictions were kept apart before scoring (`None`: as predicted).
    pub clearance: Option<f64>,
    /// The speed (m/s) under which a target standing still held its place in that
    /// (`None`: every target gave way, or no clearance).
    pub clearance_holds_below: Option<f64>,
    pub files: Vec<FileReport>,
    pub overall: FileReport,
}

/// The folds of a data folder: every sub-folder whose `test/` holds at least one file, sorted.
pub fn list_folds(dir: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut folds = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir()
            && split_files(dir, &entry.file_name().to_string_lossy(), "test")
                .is_ok_and(|f| !f.is_empty())
        {
            folds.push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    folds.sort();
    Ok(folds)
}

/// The scene of a tracks file: its stem without a `_train` or `_val` suffix
/// (`crowds_zara01_train.txt` and `crowds_zara01.txt` are both `crowds_zara01`).
fn scene_of(file: &str) -> &str {
    let stem = file.rsplit_once('.').map_or(file, |(stem, _)| stem);
    stem.strip_suffix("_train")
        .or_else(|| stem.strip_suffix("_val"))
        .unwrap_or(stem)
}

/// The scenes of `files` that a model saw in training: those of the `train_files` and
/// `val_files` of its training metadata (a weights file's `training`). A score on such a
/// scene is not a held-out result (the ETH/UCY folds split each scene's recording into train,
/// val and test parts, so a model trained on every fold's train files has seen part of every
/// test scene).
pub fn seen_scenes(training: &serde_json::Value, files: &[PathBuf]) -> Vec<String> {
    let trained: std::collections::BTreeSet<&str> = ["train_files", "val_files"]
        .iter()
        .filter_map(|key| training.get(key)?.as_array())
        .flatten()
        .filter_map(|f| f.as_str())
        .map(scene_of)
        .collect();
    let mut seen: Vec<String> = files
        .iter()
        .filter_map(|p| p.file_name()?.to_str())
        .map(scene_of)
        .filter(|scene| trained.contains(scene))
        .map(str::to_string)
        .collect();
    seen.dedup();
    seen
}

/// The tracks files of `DIR/FOLD/SPLIT/`, sorted by name (hidden files skipped).
pub fn split_files(dir: &Path, fold: &str, split: &str) -> Result<Vec<PathBuf>> {
    let folder = dir.join(fold).join(split);
    let entries = std::fs::read_dir(&folder).map_err(|source| Error::Io {
        path: folder.clone(),
        source,
    })?;
    let mut files: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && !p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// Scores one window; returns its error sums.
fn score_window(
    predictor: &dyn Predictor,
    agents: &[AgentHistory],
    futures: &[Vec<[f64; 2]>],
    options: &EvalOptions,
) -> Result<ErrorSums> {
    let t_future = futures.first().map_or(0, |f| f.len());
    let mut prediction = predictor.predict(agents, t_future)?;
    if prediction.positions.len() != agents.len()
        || prediction.positions.iter().any(|p| p.len() != t_future)
    {
        return Err(Error::invalid(
            format!("predictor `{}`", predictor.name()),
            format!(
                "returned {} tracks for {} agents (each must have {} steps)",
                prediction.positions.len(),
                agents.len(),
                t_future
            ),
        ));
    }
    if let Some(c) = options.clearance {
        c.apply(agents, &mut prediction.positions);
    }
    let mut sums = ErrorSums::default();
    for (p, t) in prediction.positions.iter().zip(futures) {
        sums.add_track(p, t);
    }
    let all_modes = prediction_modes(&prediction, options.modes)?;
    for (m, t) in all_modes.iter().zip(futures) {
        sums.add_modes(m.iter().map(|m| m.positions.as_slice()), t);
    }
    for c in window_collisions(&prediction.positions, futures) {
        sums.add_collisions(c);
    }
    if let Some((maps, logits)) = prediction
        .maps
        .as_ref()
        .and_then(|m| Some((m, m.logits.as_ref()?)))
    {
        let grid = Grid::future(&maps.config);
        for ((i, frame), truth) in maps.frames.iter().enumerate().zip(futures) {
            for (s, &p) in truth.iter().enumerate().take(logits.shape()[1]) {
                let map = logits.slice(ndarray::s![i, s, .., ..]);
                sums.add_nll(nll_at(&grid, map, frame.future_to_local(s, p)));
            }
        }
    }
    if let Some(maps) = &prediction.maps {
        let gt = build_ground_truth(&maps.config, &maps.frames, futures)?;
        if gt.ogm.shape() != maps.maps.shape() {
            return Err(Error::shape(
                "predicted maps",
                gt.ogm.shape(),
                maps.maps.shape(),
            ));
        }
        sums.add_maps(maps.maps.view(), gt.ogm.view());
    }
    Ok(sums)
}

/// Evaluates `predictor` on the files of `DIR/FOLD/SPLIT/`. `progress(done, total)` is called
/// from the calling thread as windows complete (total = all windows of the split).
pub fn evaluate_split(
    predictor: &dyn Predictor,
    dir: &Path,
    fold: &str,
    split: &str,
    options: &EvalOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<FoldReport> {
    if options.modes == 0 {
        return Err(Error::invalid("modes", "must be at least 1"));
    }
    if options.t_obs == 0 || options.t_pred <= options.t_obs {
        return Err(Error::invalid(
            "eval options",
            format!(
                "t_pred = {} must exceed t_obs = {} > 0",
                options.t_pred, options.t_obs
            ),
        ));
    }
    let files = split_files(dir, fold, split)?;
    if files.is_empty() {
        return Err(Error::Tracks {
            file: dir.join(fold).join(split).display().to_string(),
            reason: "no tracks files".into(),
        });
    }
    let mut per_file = Vec::new();
    for path in &files {
        let tracks = read_tracks_path(path)?;
        let w = windows(
            &tracks,
            options.t_pred,
            options.stride,
            options.default_width,
        );
        per_file.push((path, w));
    }
    let total: usize = per_file.iter().map(|(_, w)| w.len()).sum();
    progress(0, total);
    // Chunks keep the progress callback on this thread; sums are merged in window order, so
    // the result does not depend on the number of threads.
    const CHUNK: usize = 32;
    let mut done = 0;
    let mut overall = ErrorSums::default();
    let mut reports = Vec::new();
    for (path, wins) in &per_file {
        let mut file_sums = ErrorSums::default();
        for chunk in wins.chunks(CHUNK) {
            let sums: Vec<Result<ErrorSums>> = chunk
                .par_iter()
                .map(|w| {
                    score_window(
                        predictor,
                        &w.histories(options.t_obs),
                        &w.futures(options.t_obs),
                        options,
                    )
                })
                .collect();
            for s in sums {
                file_sums.merge(&s?);
            }
            done += chunk.len();
            progress(done, total);
        }
        overall.merge(&file_sums);
        reports.push(report(
            path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            ),
            wins.len(),
            options.modes,
            &file_sums,
        ));
    }
    Ok(FoldReport {
        predictor: predictor.name(),
        fold: fold.to_string(),
        split: split.to_string(),
        clearance: options.clearance.map(|c| c.distance),
        clearance_holds_below: options.clearance.and_then(|c| c.hold_below),
        overall: report("all".into(), total, options.modes, &overall),
        files: reports,
    })
}

fn report(file: String, windows: usize, modes: usize, sums: &ErrorSums) -> FileReport {
    FileReport {
        file,
        windows,
        targets: sums.targets,
        ade: sums.ade(),
        fde: sums.fde(),
        mse: sums.mse(),
        modes,
        min_ade: sums.min_ade(),
        min_fde: sums.min_fde(),
        nll: sums.nll(),
        nll_outside: sums.nll_outside(),
        col_pred: sums.col_pred(),
        col_gt: sums.col_gt(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::{ConstantVelocity, Linear};
    use std::cell::Cell;

    #[test]
    fn seen_scenes_come_from_the_training_metadata() {
        let training = serde_json::json!({
            "train_files": ["crowds_zara01_train.txt", "biwi_eth_train.txt"],
            "val_files": ["students001_val.txt"],
        });
        let files = |names: &[&str]| names.iter().map(PathBuf::from).collect::<Vec<_>>();
        assert_eq!(
            seen_scenes(&training, &files(&["d/zara1/test/crowds_zara01.txt"])),
            ["crowds_zara01"]
        );
        assert_eq!(
            seen_scenes(&training, &files(&["students001.txt", "students003.txt"])),
            ["students001"]
        );
        assert!(seen_scenes(&training, &files(&["crowds_zara02.txt"])).is_empty());
        assert!(seen_scenes(&serde_json::json!({}), &files(&["biwi_eth.txt"])).is_empty());
    }

    #[test]
    fn straight_walkers_score_zero() {
        let dir = std::env::temp_dir().join(format!("visionnet-eval-{}", std::process::id()));
        let test = dir.join("demo").join("test");
        std::fs::create_dir_all(&test).unwrap();
        let mut text = String::new();
        for f in 0..25 {
            for a in 0..3 {
                text += &format!(
                    "{}\t{}\t{}\t{}\n",
                    f * 10,
                    a,
                    0.4 * f as f64,
                    a as f64 - 0.1 * f as f64
                );
            }
        }
        std::fs::write(test.join("walk.txt"), text).unwrap();
        assert_eq!(list_folds(&dir).unwrap(), vec!["demo".to_string()]);
        let calls = Cell::new(0);
        for p in [&ConstantVelocity as &dyn Predictor, &Linear] {
            let r = evaluate_split(p, &dir, "demo", "test", &EvalOptions::default(), &|d, t| {
                assert!(d <= t);
                calls.set(calls.get() + 1);
            })
            .unwrap();
            assert_eq!((r.overall.windows, r.overall.targets), (6, 18));
            assert!(r.overall.ade < 1e-9 && r.overall.fde < 1e-9 && r.overall.mse.is_none());
            assert_eq!(r.files[0].file, "walk.txt");
            // One mode each, no maps, walkers 1 m apart: min-of-K is the ADE, no NLL, no
            // collisions.
            let options = EvalOptions {
                modes: 20,
                ..EvalOptions::default()
            };
            let r = evaluate_split(p, &dir, "demo", "test", &options, &|_, _| {}).unwrap();
            assert!((r.overall.min_ade - r.overall.ade).abs() < 1e-12);
            assert!((r.overall.min_fde - r.overall.fde).abs() < 1e-12);
            assert_eq!(
                (r.overall.nll, r.overall.col_pred, r.overall.col_gt),
                (None, 0.0, 0.0)
            );
            let zero = EvalOptions {
                modes: 0,
                ..EvalOptions::default()
            };
            let err = evaluate_split(p, &dir, "demo", "test", &zero, &|_, _| {}).unwrap_err();
            assert!(err.to_string().contains("modes"), "{err}");
        }
        assert!(calls.get() >= 4);
        assert!(evaluate_split(
            &Linear,
            &dir,
            "nope",
            "test",
            &EvalOptions::default(),
            &|_, _| {}
        )
        .is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
