//! criterion benches of the VisionNet engine: every kernel shape the two presets run
//! (`kernels`) and end-to-end `VisionNet::predict_scene` on scenes of 1, 10 and 50 agents
//! (`predict`). Short by default (10 samples, 2 s measurement) for a 2-core machine;
//! `cargo bench -- conv2d` selects by name.
/// mimalloc, keeping freed pages for the next forward pass (`visionnet_alloc`; docs/DESIGN.md,
/// *Batching and memory*).
#[global_allocator]
static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};

mod kernels;
mod predict;
mod walkers;

fn short() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2))
}

criterion_group! {
    name = benches;
    config = short();
    targets = kernels::bench, predict::bench
}
criterion_main!(benches);
