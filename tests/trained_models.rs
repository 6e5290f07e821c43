//! The shipped fold models against constant velocity on committed test data.
//!
//! `tests/fixtures/hotel_slice/hotel/test/biwi_hotel_last_quarter.txt` is the last quarter of
//! the frames of the hotel fold's `test/` scene (frame ids 13380 to 18060, 295 targets), cut
//! from `../shared/data/eth_ucy/hotel/test/biwi_hotel.txt`. On the whole test scene the hotel
//! model's ADE is below constant velocity's and its FDE above (README, Table I); of the four
//! quarters of the scene this is the one where it is better on both, and the test checks that
//! it stays so: a real forward pass of the shipped weights through the evaluator, against the
//! baseline computed on the same windows.

use std::path::Path;

use visionnet_suite::baselines::ConstantVelocity;
use visionnet_suite::evaluate::{evaluate_fold, EvalOptions};
use visionnet_suite::model::VisionNet;

#[test]
fn hotel_model_beats_constant_velocity_on_a_slice_of_its_test_scene() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model =
        VisionNet::from_file(&root.join("weights/visionnet-compact-hotel.safetensors")).unwrap();
    assert_eq!(model.training()["fold"], "hotel");
    let data = root.join("tests/fixtures/hotel_slice");
    let options = EvalOptions::from_config(model.config());
    let ours = evaluate_fold(&model, &data, "hotel", &options, &|_, _| {}).unwrap();
    let cv = evaluate_fold(&ConstantVelocity, &data, "hotel", &options, &|_, _| {}).unwrap();
    eprintln!(
        "hotel slice, {} targets: VisionNet ADE/FDE {:.3}/{:.3}, constant velocity {:.3}/{:.3}",
        ours.overall.targets, ours.overall.ade, ours.overall.fde, cv.overall.ade, cv.overall.fde
    );
    assert_eq!(ours.overall.targets, 295);
    assert_eq!(cv.overall.targets, 295);
    assert!(ours.overall.ade < cv.overall.ade, "{ours:?} vs {cv:?}");
    assert!(ours.overall.fde < cv.overall.fde, "{ours:?} vs {cv:?}");
}
