//! The data pipeline on the real ETH/UCY folds (`data/eth_ucy`, see its README):
//! window and target counts of the Social-GAN protocol per fold and split, and the
//! constant-velocity and linear baselines on each fold's test split. The folds ship with the
//! project: a missing data folder is a failure.

use std::path::PathBuf;

use visionnet_core::baselines::{ConstantVelocity, Linear};
use visionnet_core::data::location::PROJECT_DATA;
use visionnet_core::data::{read_tracks_path, windows};
use visionnet_core::evaluate::{evaluate_split, list_folds, split_files, EvalOptions};
use visionnet_core::predictor::Predictor;

/// The project's copy of the folds (`data/eth_ucy`). It is part of the repository, so a
/// missing folder fails the tests rather than skipping them.
fn data_dir() -> PathBuf {
    let dir = PathBuf::from(PROJECT_DATA);
    assert!(
        dir.join("zara1").join("test").is_dir(),
        "the ETH/UCY folds are missing from {} (data/eth_ucy is part of the repository)",
        dir.display()
    );
    dir
}

/// The table of `eth_ucy/README.md`: (fold, [(windows, targets); train, val, test]).
const COUNTS: [(&str, [(usize, usize); 3]); 5] = [
    ("eth", [(2785, 29809), (660, 5349), (70, 181)]),
    ("hotel", [(2594, 29152), (621, 5136), (301, 1053)]),
    ("univ", [(2076, 9231), (530, 2708), (947, 24334)]),
    ("zara1", [(2322, 28010), (605, 5118), (602, 2253)]),
    ("zara2", [(2112, 25507), (501, 4173), (921, 5833)]),
];

#[test]
fn window_and_target_counts_match_the_readme() {
    let dir = data_dir();
    assert_eq!(
        list_folds(&dir).unwrap(),
        COUNTS
            .iter()
            .map(|(f, _)| f.to_string())
            .collect::<Vec<_>>()
    );
    for (fold, expected) in COUNTS {
        for (split, &(want_windows, want_targets)) in ["train", "val", "test"].iter().zip(&expected)
        {
            let (mut n_windows, mut n_targets) = (0, 0);
            for file in split_files(&dir, fold, split).unwrap() {
                let tracks = read_tracks_path(&file).unwrap();
                assert_eq!(tracks.frame_step, 10, "{}", file.display());
                for w in windows(&tracks, 20, 1, 0.5) {
                    n_windows += 1;
                    n_targets += w.agent_ids.len();
                }
            }
            assert_eq!(
                (n_windows, n_targets),
                (want_windows, want_targets),
                "{fold}/{split}"
            );
        }
    }
}

/// Prints the baselines per fold (`cargo test --test pipeline -- --nocapture`).
#[test]
fn baselines_on_every_test_split() {
    let dir = data_dir();
    let options = EvalOptions::default();
    println!(
        "{:<8} {:>14} {:>14}",
        "fold", "CV ADE/FDE", "linear ADE/FDE"
    );
    for (fold, expected) in COUNTS {
        let mut row = format!("{fold:<8}");
        for p in [&ConstantVelocity as &dyn Predictor, &Linear] {
            let r = evaluate_split(p, &dir, fold, "test", &options, &|_, _| {}).unwrap();
            assert_eq!(
                (r.overall.windows, r.overall.targets),
                expected[2],
                "{fold}"
            );
            assert!(
                r.overall.ade.is_finite() && r.overall.ade > 0.0 && r.overall.ade < r.overall.fde
            );
            row += &format!(" {:>6.3}/{:<7.3}", r.overall.ade, r.overall.fde);
        }
        println!("{row}");
    }
}
